"""Serves a small numpy policy with the Python openpi-server package, for `usvla policy check`.

It returns a (50, 6) float32 chunk that moves the probe 1 mm per step along x from the
observed state, and checks on every request that the observation arrived intact. With a
certificate and key it serves TLS: openpi-server's own connection handler and health check,
run by websockets with an `ssl.SSLContext` (openpi-server has no TLS option of its own).

    openpi_server_policy.py PORT [CERT_FILE KEY_FILE]"""

import asyncio
import ssl
import sys

import numpy as np
import websockets.asyncio.server
from openpi_client import base_policy
from openpi_server import WebsocketPolicyServer, websocket_policy_server


class Drift(base_policy.BasePolicy):
    def infer(self, obs):
        state = np.asarray(obs["state"], dtype=np.float64)
        assert state.shape == (6,), state.shape
        for key, shape in (("side_camera", (224, 224, 3)), ("wrist_camera", (224, 224, 3)),
                           ("ultrasound_camera", (480, 640, 3))):
            assert obs[key].shape == shape and obs[key].dtype == np.uint8, (key, obs[key].shape, obs[key].dtype)
        assert isinstance(obs["prompt"], str), type(obs["prompt"])
        steps = np.arange(1, 51)[:, None] * np.array([0.001, 0, 0, 0, 0, 0])
        return {"actions": (state[None, :] + steps).astype(np.float32), "policy_timing": {"infer_ms": 0.0}}


port = int(sys.argv[1])
server = WebsocketPolicyServer(Drift(), host="127.0.0.1", port=port,
                               metadata={"name": "python-drift", "chunk_length": 50})
if len(sys.argv) == 2:
    server.serve_forever()
else:
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.load_cert_chain(sys.argv[2], sys.argv[3])

    async def serve_tls():
        async with websockets.asyncio.server.serve(
            server._handler, "127.0.0.1", port, compression=None, max_size=None,
            process_request=websocket_policy_server._health_check, ssl=context,
        ) as running:
            await running.serve_forever()

    asyncio.run(serve_tls())
