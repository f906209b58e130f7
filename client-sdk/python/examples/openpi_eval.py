"""An unchanged openpi-client evaluation script, pointed at AdaWAM Serve.

    python client-sdk/python/examples/openpi_eval.py --host 127.0.0.1 --port 8000

This is how openpi's examples/libero/main.py talks to a policy server:
WebsocketClientPolicy + ActionChunkBroker with LIBERO observation keys.
"""

import argparse

import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--replan", type=int, default=5)
    args = p.parse_args()

    policy = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
    print("server metadata:", policy.get_server_metadata())
    broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=args.replan)
    rng = np.random.default_rng(0)
    for t in range(args.steps):
        obs = {
            "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": np.zeros(8, dtype=np.float32),
            "prompt": "put the red cube in the basket",
        }
        action = broker.infer(obs)["actions"]
        assert action.shape == (7,)
    print(f"{args.steps} steps done")


if __name__ == "__main__":
    main()
