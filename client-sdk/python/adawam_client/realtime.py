"""Real-time chunking on the robot's side (Black, Galliker and Levine, 2025).

:class:`RealtimeChunker` is the clock-free core: the chunk being executed,
when to ask for the next one, the prefix to send (the actions still queued
and the delay measured on earlier chunks), and where to join the new chunk
when it arrives. :class:`RealtimeExecutor` runs it against a session at a
control rate, with the request on a background thread. When a chunk comes
later than the queued actions last, the robot holds (a *stall*) and the new
chunk is joined after the actions it did execute.
"""

import collections
import concurrent.futures
import dataclasses
import time
from typing import Callable, List, Optional, Tuple

import numpy as np

from .client import ActionChunk, Session


@dataclasses.dataclass
class RealtimeStats:
    ticks: int = 0
    chunks: int = 0
    #: Ticks with no action (the next chunk was late).
    stalls: int = 0
    #: Largest change of one action value across a chunk boundary.
    max_boundary_jump: float = 0.0
    #: Each chunk's delay, in control ticks from request to arrival.
    delays: List[int] = dataclasses.field(default_factory=list)


class RealtimeChunker:
    """Asks for the next chunk when at most ``request_when_left`` actions are
    left; with ``guided`` (real-time chunking) it sends them as the prefix,
    with the largest of the last ``delay_window`` measured delays."""

    def __init__(self, request_when_left: int, guided: bool = True, initial_delay: int = 0, delay_window: int = 5):
        self.request_when_left = request_when_left
        self.guided = guided
        self.initial_delay = initial_delay
        self._recent = collections.deque(maxlen=max(1, delay_window))
        self._chunk: Optional[np.ndarray] = None
        self._next = 0
        self._pending: Optional[List[int]] = None  # [ticks, actions executed]
        self._last: Optional[np.ndarray] = None
        self._boundary = False
        self.stats = RealtimeStats()

    def remaining(self) -> int:
        return 0 if self._chunk is None else len(self._chunk) - self._next

    def pending(self) -> bool:
        return self._pending is not None

    def wants_chunk(self) -> bool:
        return self._pending is None and self.remaining() <= self.request_when_left

    def delay_estimate(self) -> int:
        return max(self._recent) if self._recent else self.initial_delay

    def request(self) -> Optional[Tuple[np.ndarray, int]]:
        """Records that an observation is sent now; returns ``(prefix, delay)``
        to send with it, or None (not guided, or nothing queued)."""
        self._pending = [0, 0]
        left = self.remaining()
        if not self.guided or left == 0:
            return None
        delay = min(self.delay_estimate(), left, len(self._chunk) - 1)
        return self._chunk[self._next:].copy(), delay

    def next_action(self) -> Optional[np.ndarray]:
        """The action for this tick, or None when the chunk is used up."""
        self.stats.ticks += 1
        executed = self.remaining() > 0
        if self._pending is not None:
            self._pending[0] += 1
            self._pending[1] += int(executed)
        if not executed:
            self.stats.stalls += 1
            return None
        a = self._chunk[self._next]
        self._next += 1
        if self._boundary and self._last is not None:
            self.stats.max_boundary_jump = max(self.stats.max_boundary_jump, float(np.abs(a - self._last).max()))
        self._boundary = False
        self._last = a
        return a

    def receive(self, chunk: ActionChunk) -> None:
        executed = 0
        if self._pending is not None:  # a chunk fetched without request() measures no delay
            ticks, executed = self._pending
            self._recent.append(ticks)
            self.stats.delays.append(ticks)
        self._pending = None
        self.stats.chunks += 1
        self._chunk = np.asarray(chunk.actions, dtype=np.float32)
        self._next = min(executed, len(self._chunk))
        self._boundary = True


class RealtimeExecutor:
    """Executes a session at ``control_hz``: ``run(ticks, observe, execute)``
    calls ``observe()`` (returning ``(images, state)``) when the next chunk is
    asked for, and ``execute(action)`` once per tick (``None``: hold still, the
    chunk is late)."""

    def __init__(self, session: Session, control_hz: float, request_when_left: int, guided: bool = True):
        self.session = session
        self.period = 1.0 / control_hz
        self.chunker = RealtimeChunker(request_when_left, guided)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self._future: Optional[concurrent.futures.Future] = None

    def _send(self, images, state) -> None:
        sent = self.chunker.request()
        extra = {} if sent is None else {"prefix": sent[0], "inference_delay": sent[1]}
        self._future = self._pool.submit(self.session.act, dict(images), np.array(state, copy=True), **extra)

    def _collect(self) -> None:
        future, self._future = self._future, None
        self.chunker.receive(future.result())

    def run(self, ticks: int, observe: Callable, execute: Callable) -> RealtimeStats:
        if self.chunker.remaining() == 0 and self._future is None:
            images, state = observe()
            self.chunker.receive(self.session.act(dict(images), np.array(state, copy=True)))
        deadline = time.monotonic()
        for _ in range(ticks):
            deadline += self.period
            if self._future is not None and self._future.done():
                self._collect()
            if self.chunker.wants_chunk():
                self._send(*observe())
            execute(self.chunker.next_action())
            time.sleep(max(0.0, deadline - time.monotonic()))
        return self.chunker.stats

    def close(self) -> None:
        if self._future is not None:
            self._collect()
        self._pool.shutdown(wait=True)
