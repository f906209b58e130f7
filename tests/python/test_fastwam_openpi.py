"""The unchanged PyPI openpi-client against a converted Fast-WAM release
served by `adawam serve --model-dir`, as openpi's LIBERO evaluation drives a
policy server: LIBERO keys, a prompt, 32-action chunks. The served actions
are the offline `adawam run` actions of the same directory (which
tests/cli.rs checks against the PyTorch reference)."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from openpi_client import websocket_client_policy

from conftest import ROOT, Server, adawam_bin, perceive_batches, run_robots


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    rel = tmp_path_factory.mktemp("fastwam") / "release"
    subprocess.run([sys.executable, str(ROOT / "models/tests/fastwam/release.py"), str(rel)], check=True,
                   capture_output=True)
    model = rel / "model"
    subprocess.run([str(adawam_bin()), "convert-fastwam", "--checkpoint", str(rel / "checkpoint.pt"),
                    "--stats", str(rel / "dataset_stats.json"), "--vae", str(rel / "vae.pth"),
                    "--text-encoder", str(rel / "t5.pth"), "--tokenizer", str(rel / "tokenizer.json"),
                    "--layout", "libero", "--attn-head-dim", "24", "--out", str(model)],
                   check=True, capture_output=True)
    return rel


@pytest.fixture(scope="module")
def fastwam_server(release):
    s = Server("--model-dir", str(release / "model"), "--max-wait-us", "200000")
    yield s
    s.stop()


def inputs(rel: pathlib.Path) -> dict:
    return json.loads((rel / "inputs.json").read_text())


def libero_obs(rel: pathlib.Path) -> dict:
    data = inputs(rel)
    return {
        "observation/image": np.asarray(Image.open(rel / "agentview0.png").convert("RGB")),
        "observation/wrist_image": np.asarray(Image.open(rel / "wrist0.png").convert("RGB")),
        "observation/state": np.asarray(data["states"][0], dtype=np.float32),
        "prompt": data["tasks"][0],
    }


def offline(rel: pathlib.Path, seed: int, steps: int = 1) -> list:
    data = inputs(rel)
    out = subprocess.run(
        [str(adawam_bin()), "run", "--model-dir", str(rel / "model"),
         "--image", f"agentview={rel / 'agentview0.png'}", "--image", f"wrist={rel / 'wrist0.png'}",
         "--state", ",".join(str(v) for v in data["states"][0]), "--task", data["tasks"][0],
         "--mode", "action_only", "--seed", str(seed), "--steps", str(steps), "--json"],
        check=True, capture_output=True, text=True)
    return [np.asarray(json.loads(line)["actions"], dtype=np.float32) for line in out.stdout.splitlines()]


def test_openpi_client_gets_the_offline_fastwam_chunks(release, fastwam_server):
    policy = websocket_client_policy.WebsocketClientPolicy(host=fastwam_server.host, port=fastwam_server.openpi_port)
    meta = policy.get_server_metadata()
    assert meta["model"] == "fastwam-libero"
    assert meta["action_horizon"] == 32 and meta["action_dim"] == 7
    assert meta["image_resolution"] == [224, 224]
    want = offline(release, seed=0, steps=2)
    obs = libero_obs(release)
    for step in range(2):
        got = policy.infer(obs)["actions"]
        assert got.shape == (32, 7) and got.dtype == np.float32
        assert np.abs(got - want[step]).max() < 1e-4, (step, np.abs(got - want[step]).max())


def test_several_openpi_robots_are_batched_on_one_fastwam_model(release, fastwam_server):
    before = fastwam_server.metrics()
    want = offline(release, seed=0)[0]

    def robot(_: int):
        policy = websocket_client_policy.WebsocketClientPolicy(host=fastwam_server.host,
                                                               port=fastwam_server.openpi_port)
        got = policy.infer(libero_obs(release))["actions"]
        assert np.abs(got - want).max() < 1e-4

    run_robots(robot, 4, timeout=300)
    after = fastwam_server.metrics()
    rows, batches = perceive_batches(before, after)
    assert rows == 4
    assert batches < 4, f"{rows} rows in {batches} batches"


def test_a_real_time_chunking_prefix_is_followed_by_fastwam(release, fastwam_server):
    policy = websocket_client_policy.WebsocketClientPolicy(host=fastwam_server.host, port=fastwam_server.openpi_port)
    want = offline(release, seed=0, steps=2)
    obs = libero_obs(release)
    first = policy.infer(obs)["actions"]
    assert np.abs(first - want[0]).max() < 1e-4
    # The robot still executes the second half of the chunk, offset in its
    # motion from what the policy would do next; 4 steps before the new
    # chunk arrives. The gripper stays a LIBERO +-1 command.
    prefix = first[16:].copy()
    prefix[:, :3] += 0.3
    guided = policy.infer(dict(obs, prefix_actions=prefix, inference_delay=4))
    assert guided["prefix_follow"]["delay_max_error"] > 0
    err = lambda a: np.abs(a[:4, :3] - prefix[:4, :3]).sum()
    assert err(guided["actions"]) < err(want[1]), (err(guided["actions"]), err(want[1]))
