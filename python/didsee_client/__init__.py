"""Python client of the didsee depth-completion daemon (iceoryx2 shared memory, numpy views)."""

from .client import Client, Completed
from .errors import (
    AnswerReleased,
    BackendError,
    Busy,
    OverMemoryBudget,
    DaemonTimeout,
    DaemonUnavailable,
    DidseeError,
    InvalidDepthRange,
    InvalidDepthScale,
    InvalidDimensions,
    InvalidEncoding,
    InvalidFlags,
    InvalidIntrinsics,
    PayloadSizeMismatch,
    RequestRejected,
    TooManyAnswersHeld,
    UnknownKind,
    VersionMismatch,
)
from .stream import CompletedSubscriber, FramePublisher
from .helpers import depth_to_mm_u16, depth_to_point_cloud, intrinsics_from_camera_info

__all__ = [
    "Client",
    "Completed",
    "FramePublisher",
    "CompletedSubscriber",
    "DidseeError",
    "AnswerReleased",
    "TooManyAnswersHeld",
    "DaemonUnavailable",
    "DaemonTimeout",
    "RequestRejected",
    "VersionMismatch",
    "UnknownKind",
    "InvalidDimensions",
    "InvalidEncoding",
    "PayloadSizeMismatch",
    "InvalidIntrinsics",
    "InvalidDepthRange",
    "InvalidDepthScale",
    "InvalidFlags",
    "BackendError",
    "Busy",
    "OverMemoryBudget",
    "depth_to_mm_u16",
    "depth_to_point_cloud",
    "intrinsics_from_camera_info",
]
