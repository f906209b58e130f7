"""The unchanged PyPI openpi-client (0.1.2) against AdaWAM Serve's openpi endpoint."""

import urllib.request

import msgpack
import numpy as np
import pytest
import websockets.sync.client
from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy

from conftest import metric, perceive_batches, run_robots

PROMPT = "put the red cube in the basket"


def libero_obs(rng: np.random.Generator, prompt: str = PROMPT) -> dict:
    # LIBERO convention: 224x224 agent view and wrist view, 8-D state, a prompt.
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8).astype(np.float32),
        "prompt": prompt,
    }


def test_episode_loop_with_client_policy_and_broker(server):
    policy = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.openpi_port)
    meta = policy.get_server_metadata()
    assert meta["image_resolution"] == [64, 64]
    assert meta["action_horizon"] == 16 and meta["action_dim"] == 7
    rng = np.random.default_rng(0)

    first = policy.infer(libero_obs(rng))
    assert first["actions"].shape == (16, 7) and first["actions"].dtype == np.float32
    assert np.isfinite(first["actions"]).all()
    assert first["server_timing"]["infer_ms"] > 0 and "prev_total_ms" not in first["server_timing"]
    timing = first["server_timing"]
    assert timing["queue_ms"] >= 0
    assert abs(timing["request_ms"] - (timing["infer_ms"] + timing["queue_ms"])) < 1e-6
    assert timing["infer_ms"] >= first["policy_timing"]["infer_ms"]
    second = policy.infer(libero_obs(rng))
    assert "prev_total_ms" in second["server_timing"]
    assert second["policy_timing"]["infer_ms"] > 0

    # A LIBERO-style loop: the broker hands out one action per control tick
    # and asks the server again when its chunk of 5 is used up.
    broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=5)
    for _ in range(12):
        action = broker.infer(libero_obs(rng))["actions"]
        assert action.shape == (7,)
        assert np.isfinite(action).all()


def test_several_clients_at_once_are_batched(server):
    before = server.metrics()

    def robot(i: int):
        policy = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.openpi_port)
        rng = np.random.default_rng(i)
        for _ in range(6):
            out = policy.infer(libero_obs(rng))
            assert out["actions"].shape == (16, 7)

    run_robots(robot, 8, timeout=120)
    after = server.metrics()
    rows, batches = perceive_batches(before, after)
    assert rows == 48
    assert rows / batches > 1.2, f"{rows} rows in {batches} batches"
    assert metric(after, 'adawam_requests_total{api="openpi",method="infer",outcome="OK"}') >= 48


def raw_connection(server):
    conn = websockets.sync.client.connect(
        f"ws://{server.host}:{server.openpi_port}", compression=None, max_size=None
    )
    meta = msgpack_numpy.unpackb(conn.recv())
    assert isinstance(meta, dict)
    return conn


@pytest.mark.parametrize(
    "payload, message",
    [
        (b"\x92\x01", "malformed msgpack"),
        ("float images", "expected uint8"),
        ("flat image", "expected a 3-D uint8 image"),
        ("missing wrist", "observation/wrist_image: missing"),
        ("short state", "observation.state: has 3 values"),
        ("zero-size image", "at least one row and one column"),
        ("numeric prompt", "prompt: expected a string, got an integer"),
        ("empty prompt", "prompt: must not be empty"),
    ],
)
def test_bad_frames_get_the_openpi_error_and_spare_other_connections(server, payload, message):
    bystander = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.openpi_port)
    rng = np.random.default_rng(1)
    bystander.infer(libero_obs(rng))

    obs = libero_obs(rng)
    if payload == "float images":
        obs["observation/image"] = obs["observation/image"].astype(np.float32)
    elif payload == "flat image":
        obs["observation/image"] = obs["observation/image"].reshape(-1)
    elif payload == "missing wrist":
        del obs["observation/wrist_image"]
    elif payload == "short state":
        obs["observation/state"] = np.zeros(3, dtype=np.float32)
    elif payload == "numeric prompt":
        obs["prompt"] = 5
    elif payload == "empty prompt":
        obs["prompt"] = "   "
    elif payload == "zero-size image":
        obs["observation/image"] = np.zeros((0, 224, 3), dtype=np.uint8)
    data = payload if isinstance(payload, bytes) else msgpack_numpy.packb(obs)

    conn = raw_connection(server)
    conn.send(data)
    reply = conn.recv()
    assert isinstance(reply, str), "an error comes as a text frame"
    assert message in reply, reply
    with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
        conn.recv()
    assert closed.value.rcvd.code == 1011

    # The other connection is unaffected.
    out = bystander.infer(libero_obs(rng))
    assert out["actions"].shape == (16, 7)


def test_healthz_reset_endpoint_session_ids_and_pings(server):
    with urllib.request.urlopen(f"http://{server.host}:{server.openpi_port}/healthz", timeout=10) as r:
        assert r.read() == b"OK\n"
    conn = raw_connection(server)
    rng = np.random.default_rng(2)
    # DreamZero / RoboArena style: explicit endpoint and session id.
    obs = dict(libero_obs(rng), endpoint="infer", session_id="episode-1")
    conn.send(msgpack_numpy.packb(obs))
    pong = conn.ping()  # sent while the step may still be running
    reply = msgpack_numpy.unpackb(conn.recv())
    assert reply["actions"].shape == (16, 7)
    assert pong.wait(timeout=10), "ping not answered"
    conn.send(msgpack_numpy.packb({"endpoint": "reset", "session_id": "episode-1"}))
    assert msgpack_numpy.unpackb(conn.recv()) == {"reset": True}
    conn.send(msgpack_numpy.packb(dict(libero_obs(rng), prompt="open the drawer")))
    assert msgpack_numpy.unpackb(conn.recv())["actions"].shape == (16, 7)
    conn.close()


def test_reply_bytes_use_binary_keys_like_the_reference(server):
    conn = raw_connection(server)
    conn.send(msgpack_numpy.packb(libero_obs(np.random.default_rng(3))))
    raw = msgpack.unpackb(conn.recv(), raw=False, strict_map_key=False)
    arr = raw["actions"]
    assert arr[b"__ndarray__"] is True and arr[b"dtype"] == "<f4" and arr[b"shape"] == [16, 7]
    conn.close()


def test_a_client_that_vanishes_mid_step_leaks_no_session(server):
    import time

    def active(text):
        return metric(text, "adawam_active_sessions")

    before = active(server.metrics())
    for i in range(3):
        conn = raw_connection(server)
        conn.send(msgpack_numpy.packb(libero_obs(np.random.default_rng(10 + i))))
        conn.close()  # gone before the reply
    deadline = time.time() + 10
    while time.time() < deadline and active(server.metrics()) != before:
        time.sleep(0.1)
    assert active(server.metrics()) == before
    # The server goes on serving.
    policy = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.openpi_port)
    assert policy.infer(libero_obs(np.random.default_rng(0)))["actions"].shape == (16, 7)


def test_a_custom_key_map_with_aloha_style_chw_images():
    from conftest import Server

    s = Server("--openpi-key-map", "front=images.cam_high:chw,wrist=images.cam_left_wrist:chw,state=state",
               "--openpi-default-prompt", "fold the towel")
    try:
        policy = websocket_client_policy.WebsocketClientPolicy(host=s.host, port=s.openpi_port)
        assert policy.get_server_metadata()["key_map"] == "custom"
        rng = np.random.default_rng(4)
        obs = {  # ALOHA convention: CHW uint8 images, no prompt
            "images": {
                "cam_high": rng.integers(0, 256, (3, 120, 160), dtype=np.uint8),
                "cam_left_wrist": rng.integers(0, 256, (3, 120, 160), dtype=np.uint8),
            },
            "state": np.zeros(8, dtype=np.float32),
        }
        out = policy.infer(obs)
        assert out["actions"].shape == (16, 7) and np.isfinite(out["actions"]).all()
    finally:
        s.stop()
