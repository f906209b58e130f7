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
    import threading

    before = server.metrics()
    # "At once": each round, every client sends when all eight are ready,
    # so the requests meet in the queue whatever the previous round's
    # replies did to their timing (dreams preempted by other robots' rows
    # answer the clients at different times).
    together = threading.Barrier(8, timeout=60)

    def robot(i: int):
        policy = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.openpi_port)
        rng = np.random.default_rng(i)
        for _ in range(6):
            obs = libero_obs(rng)
            together.wait()
            out = policy.infer(obs)
            assert out["actions"].shape == (16, 7)

    run_robots(robot, 8, timeout=120)
    after = server.metrics()
    rows, batches = perceive_batches(before, after)
    assert rows == 48
    # Rows shared batches. How many depends on how the eight sends spread
    # on this machine (26-34 batches here, with every chunk dreaming); the
    # batch formation itself is tested in the scheduler's unit tests.
    assert batches < rows, f"{rows} rows in {batches} batches: no two shared one"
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
        ("prefix of the wrong width", "prefix_actions: rows of 6 values, the model's actions have 7"),
        ("delay past the chunk", "inference_delay: 16 is not shorter than the chunk (16 actions)"),
        ("NaN in the prefix", "prefix_actions[0][3]: NaN is not finite"),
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
    elif payload == "prefix of the wrong width":
        obs["prefix_actions"] = np.zeros((4, 6), dtype=np.float32)
    elif payload == "delay past the chunk":
        obs["prefix_actions"] = np.zeros((16, 7), dtype=np.float32)
        obs["inference_delay"] = 16
    elif payload == "NaN in the prefix":
        obs["prefix_actions"] = np.zeros((4, 7), dtype=np.float32)
        obs["prefix_actions"][0, 3] = np.nan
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


class LiberoLikeEnv:
    """A stand-in for openpi's LIBERO loop: every trial starts the arm at
    the same initial pose (eef position, axis-angle, gripper), and the arm
    then moves steadily away from it as the trial runs."""

    INIT = np.array([-0.2, 0.0, 1.17, 3.14, 0.0, 0.0, 0.04, -0.04], dtype=np.float32)

    def __init__(self, rng):
        self.rng = rng

    def reset(self):
        # Settling noise of the dummy-action steps, far below the threshold.
        self.state = self.INIT + self.rng.normal(0, 1e-3, 8).astype(np.float32)

    def step(self, action):
        self.state = self.state.copy()
        self.state[:3] += 0.008 + 0.001 * np.clip(action[:3], -1, 1)

    def observation(self, prompt):
        obs = libero_obs(self.rng, prompt)
        obs["observation/state"] = self.state
        return obs


def libero_trials(policy, env, prompt, trials, steps=40, replan=5):
    """openpi's examples/libero/main.py trial loop, minus the simulator:
    one client for every trial, the same prompt, `replan` actions executed
    per chunk. Returns each trial's `episode` replies."""
    out = []
    for _ in range(trials):
        env.reset()
        plan, replies = [], []
        for _ in range(steps):
            if not plan:
                reply = policy.infer(env.observation(prompt))
                replies.append(reply["episode"])
                plan = list(reply["actions"][:replan])
            env.step(plan.pop(0))
        out.append(replies)
    return out


def boundaries(text: str) -> dict:
    return {r: metric(text, f'adawam_episode_boundaries_total{{reason="{r}"}}')
            for r in ("first", "reset", "prompt", "session_id", "idle_gap", "state_jump")}


def test_libero_trials_over_one_connection_start_new_episodes(server):
    before = boundaries(server.metrics())
    policy = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.openpi_port)
    env = LiberoLikeEnv(np.random.default_rng(11))
    trials = libero_trials(policy, env, PROMPT, trials=3)
    trials += libero_trials(policy, env, "open the top drawer", trials=1)
    after = boundaries(server.metrics())

    firsts = [t[0] for t in trials]
    assert [f["boundary"] for f in firsts] == ["first", "state_jump", "state_jump", "prompt"]
    assert len({f["session_id"] for f in firsts}) == 4, "a trial continued another's episode"
    for t in trials:
        # Within a trial: one episode, its steps counted from the start.
        assert {e["session_id"] for e in t} == {t[0]["session_id"]}
        assert [e["boundary"] for e in t[1:]] == [None] * (len(t) - 1)
        assert [e["step"] for e in t] == list(range(firsts[0]["step"], firsts[0]["step"] + len(t)))
    assert {r: after[r] - before[r] for r in after} == {
        "first": 1, "reset": 0, "prompt": 1, "session_id": 0, "idle_gap": 0, "state_jump": 2}


def test_an_idle_gap_starts_a_new_episode_and_each_check_can_be_turned_off():
    import time

    from conftest import Server

    s = Server("--openpi-idle-gap-secs", "1.5", "--openpi-state-jump", "0")
    try:
        policy = websocket_client_policy.WebsocketClientPolicy(host=s.host, port=s.openpi_port)
        env = LiberoLikeEnv(np.random.default_rng(12))
        # The state check is off: two trials in a row stay one episode.
        trials = libero_trials(policy, env, PROMPT, trials=2, steps=20)
        assert len({e["session_id"] for t in trials for e in t}) == 1
        time.sleep(2.5)
        env.reset()
        late = policy.infer(env.observation(PROMPT))["episode"]
        assert late["boundary"] == "idle_gap"
        assert late["session_id"] != trials[0][0]["session_id"]
        assert late["step"] == trials[0][0]["step"]
        counts = boundaries(s.metrics())
        assert counts["idle_gap"] == 1 and counts["state_jump"] == 0
        # After a reset message, the next observation starts the episode.
        conn = raw_connection(s)
        conn.send(msgpack_numpy.packb(libero_obs(np.random.default_rng(1))))
        first = msgpack_numpy.unpackb(conn.recv())["episode"]
        conn.send(msgpack_numpy.packb({"endpoint": "reset"}))
        assert msgpack_numpy.unpackb(conn.recv()) == {"reset": True}
        conn.send(msgpack_numpy.packb(libero_obs(np.random.default_rng(1))))
        again = msgpack_numpy.unpackb(conn.recv())["episode"]
        assert (first["boundary"], again["boundary"]) == ("first", "reset")
        assert again["session_id"] != first["session_id"]
        conn.close()
    finally:
        s.stop()


def test_a_real_time_chunking_prefix_in_an_openpi_frame_is_followed(server):
    # Two connections see the same observations (the same seed-0 episode):
    # one sends a prefix with its second frame, the other does not.
    conn, plain_conn = raw_connection(server), raw_connection(server)
    rng = np.random.default_rng(21)
    obs = libero_obs(rng)
    conn.send(msgpack_numpy.packb(obs))
    first = msgpack_numpy.unpackb(conn.recv())
    assert "prefix_follow" not in first, "a plain openpi frame gets a plain reply"
    plain_conn.send(msgpack_numpy.packb(obs))
    msgpack_numpy.unpackb(plain_conn.recv())
    # The robot will still execute the last 8 actions, 3 of them before the
    # next chunk arrives; their motion is offset from what the policy would
    # do now, so that following it shows.
    prefix = first["actions"][8:].copy()
    prefix[:, :3] += 0.05
    conn.send(msgpack_numpy.packb(dict(obs, prefix_actions=prefix, inference_delay=3)))
    given = msgpack_numpy.unpackb(conn.recv())
    plain_conn.send(msgpack_numpy.packb(obs))
    plain = msgpack_numpy.unpackb(plain_conn.recv())
    # The embedded default's ActionDiT is trained for delays up to 8
    # (action_dit.max_prefix_delay): the prefix is given, so the first 3
    # actions are the prefix's and the rest is sampled after them.
    follow = given["prefix_follow"]
    assert follow["delay_max_error"] == 0 and follow["overlap_rms_error"] > 0
    assert given["actions"].shape == (16, 7) and np.isfinite(given["actions"]).all()
    err = lambda a: np.abs(a[:3, :3] - prefix[:3, :3]).sum()
    assert err(given["actions"]) < 1e-4 < err(plain["actions"]), (err(given["actions"]), err(plain["actions"]))
    conn.close()
    plain_conn.close()
