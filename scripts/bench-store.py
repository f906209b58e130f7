#!/usr/bin/env python3
"""What the Redis session store adds to a step: sequential Act latency of one
session over HTTP, against a release server without and with --redis-url
(a local redis-server), in one run. Bounded: --steps requests per setting.

    . scripts/env.sh && cargo build --release -p adawam-server --bin adawam
    python scripts/bench-store.py --steps 300
"""

import argparse
import pathlib
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "client-sdk/python"))
from adawam_client import Client  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(*args):
    p = subprocess.Popen(
        # One libtorch thread: on this 2-core VM the default (two) makes a
        # single step ~5x slower and noisy, which would hide the store's cost.
        [str(ROOT / "target/release/adawam"), "serve", "--http-port", "0", "--grpc-port", "0",
         "--openpi-port", "0", "--torch-threads", "1", *args],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    m = re.search(r"http=(\S+)", p.stdout.readline())
    return p, f"http://{m.group(1)}"


def measure(url, steps, mode):
    c = Client(url)
    rng = np.random.default_rng(0)
    imgs = {k: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for k in ("front", "wrist")}
    s = c.create_session("put the red cube in the basket", mode=mode)
    for _ in range(20):  # warm the connection and the allocator
        s.act(imgs, np.zeros(8))
    lat = []
    for _ in range(steps):
        t = time.perf_counter()
        s.act(imgs, np.zeros(8))
        lat.append(time.perf_counter() - t)
    s.close()
    return np.percentile(lat, 50) * 1e3, np.percentile(lat, 99) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    if shutil.which("redis-server") is None:
        sys.exit("redis-server is needed (scripts/system-deps.sh)")
    tmp = tempfile.mkdtemp()
    port = free_port()
    redis = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(port), "--save", "",
                              "--appendonly", "no", "--dir", tmp], stdout=subprocess.DEVNULL)
    time.sleep(0.5)
    rows = []
    try:
        for mode in ("action_only", "forced:tr=1,vr=1"):
            for label, extra in (("in memory", ()), ("redis", ("--redis-url", f"redis://127.0.0.1:{port}"))):
                p, url = serve(*extra)
                try:
                    rows.append((mode, label, *measure(url, args.steps, mode)))
                finally:
                    p.terminate()
                    p.wait()
    finally:
        redis.kill()
    print("| mode | sessions | p50 ms | p99 ms |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} |")
    for mode in ("action_only", "forced:tr=1,vr=1"):
        mem, red = [r for r in rows if r[0] == mode]
        print(f"{mode}: redis/in-memory p50 = {red[2] / mem[2]:.2f}, +{red[2] - mem[2]:.2f} ms")


if __name__ == "__main__":
    main()
