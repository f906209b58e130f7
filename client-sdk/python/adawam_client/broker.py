"""One action per control tick, with the next chunk fetched early."""

import collections
import concurrent.futures
from typing import Callable, Deque, Mapping, Optional, Tuple

import numpy as np

from .client import ActionChunk, Session


class ActionChunkBroker:
    """Wraps a :class:`Session` for a control loop.

    ``act(images, state)`` returns one action of shape (A,). When at most
    ``threshold`` actions are left, the current observation is sent for the
    next chunk in the background while the queued actions keep being served.
    The new chunk's first actions, already in the past by the ticks that
    elapsed, are dropped; the overlap with the queued actions is merged with
    ``merge="latest"`` (the new chunk wins) or ``merge="average"``
    (``(1 - new_weight) * old + new_weight * new``).
    """

    def __init__(self, session: Session, threshold: int = 4, merge: str = "latest", new_weight: float = 0.5):
        if merge not in ("latest", "average"):
            raise ValueError(f"merge: expected 'latest' or 'average', got {merge!r}")
        self.session = session
        self.threshold = threshold
        self.merge = merge
        self.new_weight = new_weight
        self._queue: Deque[np.ndarray] = collections.deque()
        self._pending: Optional[Tuple[concurrent.futures.Future, int]] = None
        self._ticks = 0
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self.requests = 0

    def _receive(self, chunk: ActionChunk, sent_at: int) -> None:
        fresh = list(chunk.actions[self._ticks - sent_at:])
        if self.merge == "latest":
            self._queue = collections.deque(fresh)
            return
        overlap = min(len(self._queue), len(fresh))
        w = self.new_weight
        merged = [(1 - w) * self._queue[i] + w * fresh[i] for i in range(overlap)]
        self._queue = collections.deque(merged + fresh[overlap:])

    def _collect(self) -> None:
        future, sent_at = self._pending
        self._pending = None
        self._receive(future.result(), sent_at)

    def act(self, images: Mapping[str, object], state) -> np.ndarray:
        if self._pending is not None and self._pending[0].done():
            self._collect()
        if self._pending is None and len(self._queue) <= self.threshold:
            self.requests += 1
            self._pending = (self._pool.submit(self.session.act, dict(images), np.array(state, copy=True)), self._ticks)
        if not self._queue:
            self._collect()
        self._ticks += 1
        return self._queue.popleft()

    def reset(self) -> None:
        """Drops queued actions and starts a new episode."""
        if self._pending is not None:
            self._pending[0].result()
            self._pending = None
        self._queue.clear()
        self.session.reset()

    def close(self) -> None:
        self._pool.shutdown(wait=True)
