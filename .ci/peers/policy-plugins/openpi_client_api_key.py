"""The Python openpi-client with `api_key` against `usvla policy serve --api-key-env`, plain or
behind TLS (`wss://localhost`, trusting the CA file given): with the key it gets (50, 6)
actions; without it or with a wrong one the upgrade is refused with HTTP 401 before any
observation could be sent.

    openpi_client_api_key.py PORT KEY [CA_FILE]"""

import os
import sys

import numpy as np
import websockets
from openpi_client import websocket_client_policy

port, key = int(sys.argv[1]), sys.argv[2]
if len(sys.argv) > 3:
    # websockets' default SSL context reads the trusted roots from here.
    os.environ["SSL_CERT_FILE"] = sys.argv[3]
    host = "wss://localhost"
else:
    host = "127.0.0.1"

obs = {
    "state": np.array([0.45, 0.0, 0.25, np.pi, 0.0, 0.0]),
    "side_camera": np.zeros((224, 224, 3), dtype=np.uint8),
    "wrist_camera": np.zeros((224, 224, 3), dtype=np.uint8),
    "ultrasound_camera": np.zeros((480, 640, 3), dtype=np.uint8),
    "prompt": "Acquire the abdominal aorta long-axis view",
}

policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=key)
actions = policy.infer(obs)["actions"]
assert actions.shape == (50, 6), actions.shape

for wrong in (None, key + "x", key[:-1]):
    try:
        websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=wrong)
    except websockets.exceptions.InvalidStatus as refused:
        assert refused.response.status_code == 401, refused
    else:
        raise AssertionError(f"the server accepted the key {wrong!r}")

print(f"openpi-client api_key over {'wss' if host.startswith('wss') else 'ws'}: "
      f"{actions.shape} with the key, HTTP 401 without it and with two wrong ones")
