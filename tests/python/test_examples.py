"""The guides' example programs run against a real server."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def run(*args):
    out = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_python_http_eval_loop(server):
    out = run(sys.executable, str(ROOT / "client-sdk/python/examples/eval_loop.py"),
              "--url", server.http, "--episodes", "2", "--max-steps", "20")
    assert "episode 1: 20 steps" in out


def test_unchanged_openpi_script(server):
    out = run(sys.executable, str(ROOT / "client-sdk/python/examples/openpi_eval.py"),
              "--host", server.host, "--port", str(server.openpi_port), "--steps", "20")
    assert "20 steps done" in out


def test_rust_grpc_robot_loop(server):
    example = ROOT / "target" / "debug" / "examples" / "robot_loop"
    assert example.exists(), "cargo test builds the examples; run scripts/test.sh"
    out = run(str(example), server.grpc)
    assert out.count("tick") == 40
