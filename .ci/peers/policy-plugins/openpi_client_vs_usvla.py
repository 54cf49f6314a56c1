"""The Python openpi-client against `usvla policy serve`: metadata, (50, 6) actions, timings,
and the error path (traceback text frame, close 1011). Prints round-trip statistics as JSON."""

import json
import statistics
import sys
import time
import urllib.request

import numpy as np
from openpi_client import msgpack_numpy
from openpi_client import websocket_client_policy
import websockets.sync.client

port = int(sys.argv[1])
repeat = int(sys.argv[2]) if len(sys.argv) > 2 else 50

with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
    assert r.status == 200, r.status

rng = np.random.default_rng(0)
obs = {
    "state": np.array([0.45, 0.0, 0.25, np.pi, 0.0, 0.0]),
    "side_camera": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
    "wrist_camera": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
    "ultrasound_camera": rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
    "prompt": "Acquire the abdominal aorta long-axis view",
}

policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = policy.get_server_metadata()
assert meta["name"] == "hold", meta
assert meta["chunk_length"] == 50, meta

reply = policy.infer(obs)
actions = reply["actions"]
assert isinstance(actions, np.ndarray), type(actions)
assert actions.shape == (50, 6), actions.shape
assert actions.dtype == np.float32, actions.dtype
assert np.allclose(actions, obs["state"][None, :], atol=1e-6), actions[0]
assert "infer_ms" in reply["server_timing"], reply.keys()
assert "infer_ms" in reply["policy_timing"], reply.keys()

times = []
for _ in range(repeat):
    t = time.perf_counter()
    policy.infer(obs)
    times.append((time.perf_counter() - t) * 1e3)

# The error path: an observation without `state` gets a traceback, then close code 1011.
with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
    msgpack_numpy.unpackb(ws.recv())
    ws.send(msgpack_numpy.packb({"prompt": "no state"}))
    text = ws.recv()
    assert isinstance(text, str) and text.startswith("Traceback"), text
    try:
        ws.recv()
        raise AssertionError("expected the server to close")
    except websockets.ConnectionClosed as closed:
        assert closed.rcvd is not None and closed.rcvd.code == 1011, closed

print(json.dumps({"python_openpi_client_round_trip_ms": {
    "n": len(times), "median": statistics.median(times), "min": min(times), "max": max(times),
    "samples": times}}))
