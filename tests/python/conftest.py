"""Fixtures: a real `adawam serve` process on 127.0.0.1 with free ports."""

import os
import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def adawam_bin() -> pathlib.Path:
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    binary = target / "debug" / "adawam"
    if not binary.exists():
        pytest.fail(f"{binary} is missing: build it first (scripts/test.sh does)")
    return binary


class Server:
    def __init__(self, *args: str, env: dict = None):
        extra = env or {}
        env = dict(os.environ, RUST_LOG="warn")
        env.pop("ADAWAM_MODEL_DIR", None)
        env.pop("ADAWAM_API_KEYS", None)
        env.update(extra)
        self.proc = subprocess.Popen(
            [str(adawam_bin()), "serve", "--host", "127.0.0.1", "--http-port", "0",
             "--grpc-port", "0", "--openpi-port", "0", *args],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
        )
        line = self.proc.stdout.readline()
        m = re.search(r"http=([\d.]+:\d+) grpc=([\d.]+:\d+) openpi=([\d.]+):(\d+)", line)
        if not m:
            self.proc.kill()
            pytest.fail(f"server did not start: {line!r}")
        self.tls = line.rstrip().endswith(" tls")
        scheme = "https" if self.tls else "http"
        self.http = f"{scheme}://{m.group(1)}"
        self.grpc = f"{scheme}://{m.group(2)}"
        self.host = m.group(3)
        self.openpi_port = int(m.group(4))

    def metrics(self) -> str:
        import urllib.request
        with urllib.request.urlopen(f"{self.http}/metrics", timeout=10) as r:
            return r.read().decode()

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.stop()


def metric(text: str, prefix: str) -> float:
    return sum(float(l.rsplit(" ", 1)[1]) for l in text.splitlines() if l.startswith(prefix))


def run_robots(robot, n: int, timeout: float):
    """Runs `robot(i)` for i < n on threads at once; raises the first error."""
    import threading
    errors = []

    def guarded(i):
        try:
            robot(i)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=guarded, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=timeout)
    assert not errors, errors


def perceive_batches(before: str, after: str) -> tuple:
    """Rows and batches of the perceive stage between two scrapes."""
    key = 'adawam_batch_size_sum{stage="perceive"}'
    rows = metric(after, key) - metric(before, key)
    count = key.replace("_sum", "_count")
    return rows, metric(after, count) - metric(before, count)
