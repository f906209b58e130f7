"""Python client for AdaWAM Serve.

    from adawam_client import Client, ActionChunkBroker
    client = Client("http://127.0.0.1:8080")
    with client.create_session("put the red cube in the basket") as session:
        chunk = session.act({"front": front_rgb, "wrist": wrist_rgb}, state)
        chunk.actions  # float32 (H, A)
"""

from .broker import ActionChunkBroker
from .client import ActionChunk, Client, Session
from .realtime import RealtimeChunker, RealtimeExecutor, RealtimeStats
from .errors import (
    AdaWamError,
    Busy,
    Conflict,
    ConnectError,
    DeadlineExceeded,
    InvalidArgument,
    NotFound,
    PayloadTooLarge,
    ResourceExhausted,
    ServerError,
    StepMismatch,
    Unauthenticated,
    Unavailable,
)

__all__ = [
    "ActionChunk", "ActionChunkBroker", "AdaWamError", "Busy", "Client", "Conflict", "ConnectError",
    "DeadlineExceeded", "InvalidArgument", "NotFound", "PayloadTooLarge", "ResourceExhausted",
    "RealtimeChunker", "RealtimeExecutor", "RealtimeStats", "ServerError", "Session", "StepMismatch",
    "Unauthenticated", "Unavailable",
]
