"""The HTTP client, the session handle and the action chunk."""

import base64
import dataclasses
import io
import time
from typing import Dict, Mapping, Optional, Union

import numpy as np
import requests

from . import errors

ImageLike = Union[np.ndarray, bytes]


@dataclasses.dataclass
class ActionChunk:
    """One chunk: ``actions`` is a float32 array of shape (H, A)."""

    actions: np.ndarray
    step: int
    subtask: str
    text_fired: bool
    visual_fired: bool
    text_prob: float
    visual_prob: float
    queue_ms: float
    compute_ms: Dict[str, float]
    dreams: Dict[str, bytes]
    client_timestamp: Optional[float] = None
    #: <VR> fired but the server skipped the dream (its visual backlog was full).
    visual_skipped: bool = False
    #: <TR> fired but the server skipped the text stage (its text backlog was full).
    text_skipped: bool = False
    #: <TR> ran and the reasoner's answer hit its token limit (the subtask is cut).
    subtask_truncated: bool = False
    #: How unlike the model's training frames the observation was (about 1
    #: or below in distribution), when the model reports it.
    input_novelty: Optional[float] = None
    #: The server answered a resend of an already applied step with its
    #: stored reply (exactly-once steps): nothing was computed.
    replayed: bool = False
    #: Real-time chunking: how closely the chunk followed the request's
    #: ``prefix`` (``{"delay_max_error", "overlap_rms_error"}``, in the model's
    #: normalized action units), or None.
    prefix_follow: Optional[Dict[str, float]] = None


#: Header carrying the session id on every session-scoped request, so a
#: front proxy can route a session's requests to one replica.
SESSION_HEADER = "x-session-id"


def _image(camera: str, img: ImageLike) -> object:
    if isinstance(img, (bytes, bytearray)):
        return base64.b64encode(bytes(img)).decode()
    arr = np.asarray(img)
    if arr.dtype != np.uint8 or arr.ndim != 3:
        raise errors.InvalidArgument(
            f"images.{camera}: expected a uint8 HxWxC array or PNG/JPEG bytes, got {arr.dtype} {arr.shape}"
        )
    return {"shape": list(arr.shape), "data": base64.b64encode(np.ascontiguousarray(arr).tobytes()).decode()}


class Client:
    """A client of one AdaWAM Serve HTTP endpoint, e.g. ``Client("http://127.0.0.1:8080")``.

    Connecting is retried (``retries`` times, doubling ``backoff``). A
    request that reached the server is sent again only by
    :meth:`Session.act`, which names the step it is for: a resend after a
    lost reply gets the stored reply instead of advancing the episode twice.

    ``api_key`` is sent as ``Authorization: Bearer <key>`` (servers started
    with API keys refuse calls without one). For ``https://`` URLs,
    ``ca_cert`` is the path of a PEM CA bundle to trust (a private or
    self-signed server certificate); by default the system's roots are used.
    """

    def __init__(
        self,
        url: str,
        timeout: float = 30.0,
        retries: int = 5,
        backoff: float = 0.1,
        api_key: Optional[str] = None,
        ca_cert: Optional[str] = None,
    ):
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.retries = retries
        self.backoff = backoff
        self._http = requests.Session()
        if api_key is not None:
            if not api_key or any(c.isspace() for c in api_key):
                raise errors.InvalidArgument("api_key: must be non-empty, without whitespace")
            self._http.headers["Authorization"] = f"Bearer {api_key}"
        # Passed on every request: requests lets REQUESTS_CA_BUNDLE override
        # a session-wide setting.
        self._verify = ca_cert if ca_cert is not None else True

    def __repr__(self) -> str:
        # Never shows the key.
        return f"Client({self.url!r})"

    def _request(
        self,
        method: str,
        path: str,
        body: Optional[dict] = None,
        timeout_ms: Optional[int] = None,
        session_id: Optional[str] = None,
    ):
        headers = {"x-timeout-ms": str(timeout_ms)} if timeout_ms is not None else {}
        if session_id is not None:
            # Lets a front proxy keep a session on one replica (deploy/envoy).
            headers[SESSION_HEADER] = session_id
        wait = self.backoff
        for attempt in range(max(1, self.retries)):
            try:
                r = self._http.request(
                    method, self.url + path, json=body, headers=headers, timeout=self.timeout, verify=self._verify
                )
                break
            except requests.exceptions.ConnectionError as e:
                if attempt + 1 >= self.retries:
                    raise errors.ConnectError(f"cannot reach {self.url}: {e}") from e
                time.sleep(wait)
                wait *= 2
        if r.status_code >= 400:
            raise errors.from_response(r.status_code, r.text, r.headers.get("retry-after"))
        return r.json() if r.content else None

    def model_info(self) -> dict:
        """Observation and action specs, config and version."""
        return self._request("GET", "/v1/model")

    def create_session(self, task: str, mode: str = "adaptive", seed: int = 0, return_dreams: bool = False) -> "Session":
        """Starts a session. ``mode``: adaptive, always_visual, action_only,
        no_text_reasoning, no_visual_reasoning or forced:tr=0|1,vr=0|1."""
        body = {"task": task, "mode": mode, "seed": seed, "return_dreams": return_dreams}
        info = self._request("POST", "/v1/sessions", body)
        return Session(self, info["session_id"], next_step=0)

    def session(self, session_id: str) -> "Session":
        """A handle on an existing session by id (for example after a
        reconnect through another replica). Its first step names no step
        index; every later one does."""
        return Session(self, session_id, next_step=None)

    def resume(self, session_id: str, next_step: int) -> "Session":
        """A handle on an existing session whose next step the robot knows
        (kept across its own restart): resending the step whose reply was
        lost, on any replica, gets the stored reply."""
        return Session(self, session_id, next_step=next_step)

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Session:
    """A handle on one server-side session; also a context manager that closes it.

    ``next_step`` is the episode step the next :meth:`act` names (``None``
    when unknown: a handle from :meth:`Client.session` before its first step).
    """

    def __init__(self, client: Client, session_id: str, next_step: Optional[int] = 0):
        self.client = client
        self.id = session_id
        self.next_step = next_step

    def act(
        self,
        images: Mapping[str, ImageLike],
        state,
        client_timestamp: Optional[float] = None,
        timeout_ms: Optional[int] = None,
        prefix=None,
        inference_delay: int = 0,
    ) -> ActionChunk:
        """One step: camera images (uint8 HxWx3 arrays or PNG/JPEG bytes) and the
        proprio state in, an :class:`ActionChunk` out.

        Real-time chunking: ``prefix`` (shape (k, A), robot units) is what the
        robot will still execute from its previous chunk while this one is
        computed, and ``inference_delay`` the control steps until it arrives;
        the chunk's first ``inference_delay`` actions then follow the prefix
        and the rest continue from it (:class:`adawam_client.RealtimeExecutor`
        does this for a control loop).

        Exactly once: the request names its step. When the reply is lost (the
        connection broke, the server was unavailable, the session was still
        busy with the lost attempt, or another replica raced) it is resent up
        to ``client.retries`` times, and a step the server had already applied
        comes back as its stored reply (``chunk.replayed``)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if not np.isfinite(state).all():
            bad = int(np.flatnonzero(~np.isfinite(state))[0])
            raise errors.InvalidArgument(f"observation.state[{bad}]: value {state[bad]} is not finite")
        body = {
            "images": {cam: _image(cam, img) for cam, img in images.items()},
            "state": state.tolist(),
            "client_timestamp": client_timestamp,
            "step": self.next_step,
        }
        if prefix is not None:
            prefix = np.asarray(prefix, dtype=np.float64)
            if prefix.ndim != 2:
                raise errors.InvalidArgument(f"prefix_actions: expected shape (rows, action_dim), got {prefix.shape}")
            body["prefix_actions"] = prefix.tolist()
            body["inference_delay"] = int(inference_delay)
        attempts = max(1, self.client.retries) if self.next_step is not None else 1
        wait = self.client.backoff
        for attempt in range(attempts):
            try:
                c = self.client._request("POST", f"/v1/sessions/{self.id}/act", body, timeout_ms, self.id)
                break
            except (requests.exceptions.RequestException, errors.Unavailable, errors.Busy, errors.Conflict):
                if attempt + 1 >= attempts:
                    raise
                time.sleep(wait)
                wait *= 2
        self.next_step = c["step"] + 1
        return ActionChunk(
            actions=np.asarray(c["actions"], dtype=np.float32).reshape(c["horizon"], c["action_dim"]),
            step=c["step"],
            subtask=c["subtask"],
            text_fired=c["router"]["text"],
            visual_fired=c["router"]["visual"],
            text_prob=c["router"]["text_prob"],
            visual_prob=c["router"]["visual_prob"],
            queue_ms=c["queue_ms"],
            compute_ms=c["compute_ms"],
            dreams={f"{d['camera']}+{d['future']}": base64.b64decode(d["png"]) for d in c["dreams"]},
            client_timestamp=c.get("client_timestamp"),
            visual_skipped=c["router"].get("visual_skipped", False),
            text_skipped=c["router"].get("text_skipped", False),
            subtask_truncated=c["router"].get("subtask_truncated", False),
            input_novelty=c["router"].get("input_novelty"),
            replayed=c.get("replayed", False),
            prefix_follow=c.get("prefix_follow"),
        )

    def info(self) -> dict:
        """The session's state (step, subtask, history frames, …)."""
        return self.client._request("GET", f"/v1/sessions/{self.id}", session_id=self.id)

    def reset(self) -> dict:
        """Starts a new episode in the same session (its next step is 0)."""
        info = self.client._request("POST", f"/v1/sessions/{self.id}/reset", {}, session_id=self.id)
        self.next_step = 0
        return info

    def close(self) -> None:
        """Frees the session on the server."""
        self.client._request("DELETE", f"/v1/sessions/{self.id}", session_id=self.id)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            self.close()
        except errors.NotFound:
            pass
