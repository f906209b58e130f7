"""The cost of real-time chunking: the ActionDiT's compute per chunk with a
prefix and without, measured by the server itself (`compute_ms.action_dit`
of each reply), on one action-only session over HTTP, alternating the two.
A prefix whose delay the model was trained for (`action_dit.max_prefix_delay`)
is given (no extra pass); any other is guided (one backward pass through
the ActionDiT per flow step): pick which with --delay.

    python3 loadtests/rtc_cost.py --url http://127.0.0.1:8080 --steps 200
"""

import argparse
import statistics

import numpy as np

from adawam_client import Client


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--delay", type=int, default=3)
    a = p.parse_args()
    rng = np.random.default_rng(0)
    frames = {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")}
    state = np.full(8, 0.3)
    plain, prefixed = [], []
    with Client(a.url).create_session("put the red cube in the basket", mode="action_only") as s:
        chunk = s.act(frames, state)
        half = chunk.actions.shape[0] // 2
        for i in range(a.steps):
            if i % 2 == 0:
                chunk = s.act(frames, state)
                plain.append(chunk.compute_ms["action_dit"])
            else:
                chunk = s.act(frames, state, prefix=chunk.actions[half:], inference_delay=a.delay)
                prefixed.append(chunk.compute_ms["action_dit"])
    mp, mg = statistics.median(plain), statistics.median(prefixed)
    print(f"action_dit median: {mp:.2f} ms without a prefix, {mg:.2f} ms with one of delay "
          f"{a.delay} ({len(plain)} and {len(prefixed)} chunks); ratio {mg / mp:.2f}")


if __name__ == "__main__":
    main()
