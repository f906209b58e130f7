"""A LIBERO-style evaluation loop over HTTP with the AdaWAM Python client.

    python client-sdk/python/examples/eval_loop.py --url http://127.0.0.1:8080

Replace `render()` and `step_env()` with your simulator.
"""

import argparse

import numpy as np

from adawam_client import ActionChunkBroker, Client


def render(rng):
    """Your simulator's camera images: uint8 HxWx3 (any size; the server resizes)."""
    return {
        "front": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
    }


def step_env(state, action):
    """Your simulator's step; returns the next proprio state and `done`."""
    return state + 0.01 * action[: state.shape[0]].mean(), False


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--task", default="put both the red cube and the blue cylinder in the basket")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--mode", default="adaptive")
    args = p.parse_args()

    client = Client(args.url)
    spec = client.model_info()
    rng = np.random.default_rng(0)
    with client.create_session(args.task, mode=args.mode, seed=0) as session:
        broker = ActionChunkBroker(session, threshold=4, merge="latest")
        for episode in range(args.episodes):
            state = np.zeros(spec["state_dim"], dtype=np.float32)
            for t in range(args.max_steps):
                action = broker.act(render(rng), state)
                state, done = step_env(state, action)
                if done:
                    break
            print(f"episode {episode}: {t + 1} steps, {broker.requests} chunk requests so far")
            broker.reset()
        broker.close()


if __name__ == "__main__":
    main()
