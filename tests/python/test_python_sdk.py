"""The project's Python client (client-sdk/python) against a real server."""

import numpy as np
import pytest

import adawam_client
from adawam_client import ActionChunkBroker, Client

TASK = "put both the red cube and the blue cylinder in the basket"


def frames(rng, size=64):
    return {
        "front": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
    }


def test_session_lifecycle_and_chunks_as_numpy(server):
    client = Client(server.http)
    info = client.model_info()
    assert info["cameras"] == ["front", "wrist"]
    rng = np.random.default_rng(0)
    with client.create_session(TASK, mode="forced:tr=1,vr=1", seed=3, return_dreams=True) as s:
        c = s.act(frames(rng), np.zeros(8), client_timestamp=2.5)
        assert c.actions.shape == (16, 7) and c.actions.dtype == np.float32
        assert np.isfinite(c.actions).all()
        assert c.step == 0 and c.visual_fired and c.text_fired and c.client_timestamp == 2.5
        assert c.compute_ms["video_dit"] > 0
        assert len(c.dreams) == 4 and all(png.startswith(b"\x89PNG") for png in c.dreams.values())
        assert s.info()["step"] == 1
        s.reset()
        assert s.info()["step"] == 0
        session_id = s.id
    with pytest.raises(adawam_client.NotFound):
        adawam_client.Session(client, session_id).act(frames(rng), np.zeros(8))


def test_typed_errors_name_the_field(server):
    client = Client(server.http)
    rng = np.random.default_rng(1)
    s = client.create_session(TASK)
    with pytest.raises(adawam_client.InvalidArgument, match=r"observation.state: has 3 values"):
        s.act(frames(rng), np.zeros(3))
    with pytest.raises(adawam_client.InvalidArgument, match=r"observation.state\[1\]"):
        s.act(frames(rng), [0.0, float("nan")] + [0.0] * 6)
    with pytest.raises(adawam_client.InvalidArgument, match="missing camera `wrist`"):
        s.act({"front": frames(rng)["front"]}, np.zeros(8))
    with pytest.raises(adawam_client.InvalidArgument, match="mode"):
        client.create_session(TASK, mode="sometimes")
    with pytest.raises(adawam_client.InvalidArgument, match="task: must not be empty"):
        client.create_session("   ")
    # Images of another resolution are resized by the server.
    assert s.act(frames(rng, size=100), np.zeros(8)).actions.shape == (16, 7)
    s.close()
    with pytest.raises(adawam_client.ConnectError):
        Client("http://127.0.0.1:9", retries=2, backoff=0.01).model_info()


@pytest.mark.parametrize("merge", ["latest", "average"])
def test_libero_style_evaluation_loop_with_the_broker(server, merge):
    # A LIBERO-style loop: one action per control tick for a fixed budget,
    # reset between episodes; the broker refills early at 4 actions left.
    client = Client(server.http)
    rng = np.random.default_rng(2)
    session = client.create_session(TASK, mode="adaptive", seed=7)
    broker = ActionChunkBroker(session, threshold=4, merge=merge)
    for episode in range(2):
        for _ in range(30):
            action = broker.act(frames(rng), rng.standard_normal(8))
            assert action.shape == (7,) and np.isfinite(action).all()
        broker.reset()
    broker.close()
    assert 4 <= broker.requests <= 10, broker.requests
    session.close()


class DropFirstActReply:
    """A TCP proxy in front of the server that forwards every request and
    swallows the server's reply to the first ``/act``: the step was applied,
    and the client sees its connection close without an answer."""

    def __init__(self, upstream: str):
        import socket
        import threading
        from urllib.parse import urlparse

        u = urlparse(upstream)
        self.upstream = (u.hostname, u.port)
        self.dropped = 0
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        import threading

        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn):
        import socket

        with conn:
            data = b""
            while b"\r\n\r\n" not in data:
                chunk = conn.recv(65536)
                if not chunk:
                    return
                data += chunk
            head, body = data.split(b"\r\n\r\n", 1)
            lines = head.split(b"\r\n")
            length = 0
            kept = []
            for line in lines[1:]:
                name = line.split(b":", 1)[0].strip().lower()
                if name == b"content-length":
                    length = int(line.split(b":", 1)[1])
                if name != b"connection":
                    kept.append(line)
            while len(body) < length:
                body += conn.recv(65536)
            request = b"\r\n".join([lines[0], *kept, b"Connection: close"]) + b"\r\n\r\n" + body
            with socket.create_connection(self.upstream) as up:
                up.sendall(request)
                reply = b""
                while chunk := up.recv(65536):
                    reply += chunk
            if b"/act " in lines[0] and self.dropped == 0:
                self.dropped += 1
                return
            conn.sendall(reply)

    def close(self):
        self.sock.close()


def test_a_lost_reply_is_resent_and_answered_with_the_stored_reply(server):
    rng = np.random.default_rng(4)
    obs = [frames(rng) for _ in range(2)]
    direct = Client(server.http)
    ref = direct.create_session(TASK, seed=11)
    expected = [ref.act(o, np.zeros(8)) for o in obs]
    proxy = DropFirstActReply(server.http)
    try:
        client = Client(proxy.url, retries=3, backoff=0.01)
        s = client.create_session(TASK, seed=11)
        first = s.act(obs[0], np.zeros(8))
        assert proxy.dropped == 1
        assert first.replayed and first.step == 0 and s.next_step == 1
        np.testing.assert_array_equal(first.actions, expected[0].actions)
        assert direct.session(s.id).info()["step"] == 1, "the resend did not advance the episode"
        second = s.act(obs[1], np.zeros(8))
        assert not second.replayed and second.step == 1
        np.testing.assert_array_equal(second.actions, expected[1].actions)
        # A handle that knows the step resends it; a wrong step is refused.
        again = client.resume(s.id, 1).act(obs[1], np.zeros(8))
        assert again.replayed
        np.testing.assert_array_equal(again.actions, second.actions)
        with pytest.raises(adawam_client.StepMismatch, match=r"step: the request is for step 7"):
            client.resume(s.id, 7).act(obs[1], np.zeros(8))
        s.reset()
        assert s.next_step == 0
        s.close()
    finally:
        proxy.close()


def test_the_realtime_executor_runs_at_the_control_rate_with_prefixes(server):
    from adawam_client import RealtimeChunker, RealtimeExecutor

    client = Client(server.http)
    rng = np.random.default_rng(5)
    executed = []

    def observe():
        return {"front": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)}, np.zeros(8)

    with client.create_session("put the red cube in the basket", mode="action_only") as session:
        ex = RealtimeExecutor(session, control_hz=100.0, request_when_left=8)
        stats = ex.run(60, observe, executed.append)
        ex.close()
    assert len(executed) == 60 and stats.ticks == 60
    # The first chunk, then at least one asked for in the loop (more when
    # the server answers within the 8 ticks the queue lasts).
    assert stats.chunks >= 2, stats
    assert all(a is None or (a.shape == (7,) and np.isfinite(a).all()) for a in executed)
    # Every chunk after the first was requested with a prefix, and its
    # delay measured in control ticks.
    assert len(stats.delays) == stats.chunks - 1
    assert stats.stalls == sum(a is None for a in executed)


def test_the_realtime_chunker_joins_a_late_chunk_after_what_was_executed():
    from adawam_client import ActionChunk, RealtimeChunker

    def chunk(first):
        return ActionChunk(actions=(first + np.arange(4, dtype=np.float32)).reshape(4, 1), step=0, subtask="",
                           text_fired=False, visual_fired=False, text_prob=0, visual_prob=0, queue_ms=0,
                           compute_ms={}, dreams={})

    c = RealtimeChunker(request_when_left=2)
    c.receive(chunk(0.0))
    c.next_action(), c.next_action()
    prefix, delay = c.request()
    assert prefix.tolist() == [[2.0], [3.0]] and delay == 0
    assert [c.next_action()[0], c.next_action()[0], c.next_action()] == [2.0, 3.0, None]
    c.receive(chunk(10.0))
    assert c.next_action()[0] == 12.0
    assert c.stats.stalls == 1 and c.stats.delays == [3] and c.stats.max_boundary_jump == 9.0
    assert c.delay_estimate() == 3
