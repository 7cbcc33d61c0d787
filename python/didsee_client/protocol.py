"""The didsee wire contract (docs/protocol.md) as ctypes structures and constants.

Field order and types mirror didsee-proto's #[repr(C)] headers; test_protocol.py checks the
sizes and offsets that docs/protocol.md states.
"""

import ctypes

MAGIC = 0x45455344
PROTOCOL_VERSION = 1
SECTION_ALIGN = 64
ERROR_MESSAGE_LEN = 160
DEFAULT_SERVICE = "didsee/depth"

KIND_COMPLETE = 0
KIND_STATUS = 1

COLOR_RGB8 = 1
COLOR_BGR8 = 2
DEPTH_U16_SCALED = 1
DEPTH_F32_METRES = 2

FLAG_WANT_SEMANTIC = 0x1
FLAG_WANT_POINTS = 0x2
FLAG_HAS_INTRINSICS = 0x4
FLAG_MODEL_ONLY = 0x8
FLAG_WANT_SOURCE = 0x10

SECTION_DEPTH = 0x1
SECTION_CLASS_MAP = 0x2
SECTION_POINTS = 0x4
SECTION_JSON = 0x8
SECTION_SOURCE_MAP = 0x10

WARNING_DEPTH_SCALE = 0x1

SOURCE_SENSOR = 0
SOURCE_MODEL = 1
SOURCE_FILL = 2

RANGE_PRESETS = {"auto": 0, "explicit": 1, "transcg": 2, "clearpose": 3, "dreds": 4, "std": 5}

STATUS_NAMES = {
    0: "Ok",
    1: "VersionMismatch",
    2: "UnknownKind",
    3: "InvalidDimensions",
    4: "InvalidEncoding",
    5: "PayloadSizeMismatch",
    6: "InvalidIntrinsics",
    7: "InvalidDepthRange",
    8: "InvalidDepthScale",
    9: "InvalidFlags",
    10: "BackendError",
    11: "Busy",
    12: "OverMemoryBudget",
}


class RequestHeader(ctypes.Structure):
    """104 bytes, alignment 8."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("protocol_version", ctypes.c_uint16),
        ("kind", ctypes.c_uint16),
        ("request_id", ctypes.c_uint64),
        ("reply_listener_lo", ctypes.c_uint64),
        ("reply_listener_hi", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("color_encoding", ctypes.c_uint32),
        ("depth_encoding", ctypes.c_uint32),
        ("depth_scale_m_per_unit", ctypes.c_float),
        ("range_preset", ctypes.c_uint32),
        ("range_min_m", ctypes.c_float),
        ("range_max_m", ctypes.c_float),
        ("fx", ctypes.c_float),
        ("fy", ctypes.c_float),
        ("cx", ctypes.c_float),
        ("cy", ctypes.c_float),
        ("flags", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("frame_seq", ctypes.c_uint64),
        ("capture_time_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "didsee::RequestHeader"


class StageTimingsUs(ctypes.Structure):
    _fields_ = [
        ("queue_wait_us", ctypes.c_uint32),
        ("preprocess_us", ctypes.c_uint32),
        ("model_us", ctypes.c_uint32),
        ("postprocess_us", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "didsee::StageTimingsUs"


class ResponseHeader(ctypes.Structure):
    """240 bytes, alignment 8."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("protocol_version", ctypes.c_uint16),
        ("kind", ctypes.c_uint16),
        ("request_id", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("sections", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("range_min_m", ctypes.c_float),
        ("range_max_m", ctypes.c_float),
        ("num_classes", ctypes.c_uint32),
        ("warnings", ctypes.c_uint32),
        ("timings", StageTimingsUs),
        ("frame_seq", ctypes.c_uint64),
        ("capture_time_ns", ctypes.c_uint64),
        ("error_message", ctypes.c_char * ERROR_MESSAGE_LEN),
    ]

    @staticmethod
    def type_name() -> str:
        return "didsee::ResponseHeader"


def align_up(n: int, to: int = SECTION_ALIGN) -> int:
    return (n + to - 1) // to * to


def request_layout(width: int, height: int, depth_encoding: int):
    """(depth_offset, depth_len, total_len) of a request payload."""
    pixels = width * height
    depth_offset = align_up(pixels * 3)
    depth_len = pixels * (2 if depth_encoding == DEPTH_U16_SCALED else 4)
    return depth_offset, depth_len, depth_offset + depth_len


def response_layout(width: int, height: int, class_map: bool, points: bool, source: bool = False):
    """(class_offset or None, points_offset or None, total_len) of a response payload; with
    `source`, (class_offset, points_offset, source_offset, total_len)."""
    pixels = width * height
    end = pixels * 4
    class_offset = points_offset = None
    if class_map:
        class_offset = align_up(end)
        end = class_offset + pixels
    if points:
        points_offset = align_up(end)
        end = points_offset + pixels * 12
    if not source:
        return class_offset, points_offset, end
    source_offset = align_up(end)
    return class_offset, points_offset, source_offset, source_offset + pixels
