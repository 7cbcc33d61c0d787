"""Client of the didsee daemon on the official iceoryx2 Python bindings.

The frame is written straight into the loaned shared-memory request; the answer's arrays are
numpy views on the response in shared memory. The memory goes back to the daemon once the
`Completed` is released (or garbage collected) AND no array taken from it is left: an array
kept past `release()` keeps its own answer's memory borrowed, so it never shows another
answer's data. A client can hold only a few answers at once; pass `copy=True` (or `np.copy`
what you keep) to hold results for longer.
"""

from __future__ import annotations

import ctypes
import json
import os
import random
import time

import iceoryx2 as iox2
import numpy as np

from . import protocol as p
from .errors import AnswerReleased, DaemonTimeout, DaemonUnavailable, TooManyAnswersHeld, rejection

_U8_SLICE = iox2.Slice[ctypes.c_uint8]


def _view(address: int, nbytes: int, lease=None) -> np.ndarray:
    """A writable uint8 numpy view of `nbytes` at `address` (shared memory). With `lease`,
    every array derived from the view keeps the lease alive (numpy's base chain)."""
    if nbytes == 0:
        return np.zeros(0, dtype=np.uint8)
    raw = (ctypes.c_uint8 * nbytes).from_address(address)
    raw._didsee_lease = lease
    return np.frombuffer(raw, dtype=np.uint8)


class _Lease:
    """One answer's shared memory. Handed back to the daemon when the last holder (the
    `Completed`, or any array taken from it) is gone."""

    def __init__(self, response, counter: list):
        self._response = response
        self._counter = counter
        counter[0] += 1

    def __del__(self):
        response, self._response = self._response, None
        if response is not None:
            self._counter[0] -= 1
            try:
                response.delete()
            except Exception:  # the port may be gone already (interpreter exit)
                pass


def _new_header(loan, request_id: int):
    """The zeroed `RequestHeader` of a loaned request or sample, with magic, version and id."""
    h = loan.user_header().contents
    ctypes.memset(ctypes.addressof(h), 0, ctypes.sizeof(p.RequestHeader))
    h.magic = p.MAGIC
    h.protocol_version = p.PROTOCOL_VERSION
    h.request_id = request_id
    return h


def _delete_ports(owner, names) -> None:
    """Deletes each iceoryx2 port attribute of `owner` that is still set, once."""
    for name in names:
        port = getattr(owner, name, None)
        if port is not None:
            port.delete()
            setattr(owner, name, None)


def _intrinsics(K) -> tuple[float, float, float, float]:
    k = np.asarray(K, dtype=np.float64)
    if k.shape == (3, 3):
        return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if k.shape == (4,):
        fx, fy, cx, cy = (float(v) for v in k)
        return fx, fy, cx, cy
    raise ValueError(
        f"K: shape {k.shape}; pass a 3x3 camera matrix or (fx, fy, cx, cy) in pixels"
    )


def _interruptible_wait(listener, seconds: float) -> None:
    """Waits for a notification; a signal that interrupts the wait (SIGSTOP/SIGCONT, a
    handled SIGCHLD) only ends this wait early: the caller's loop checks again."""
    try:
        listener.timed_wait(iox2.Duration.from_secs_f64(seconds))
    except iox2.ListenerWaitError as e:
        if "Interrupt" not in repr(e):
            raise


def _frame_request(
    rgb,
    depth,
    *,
    depth_scale=None,
    K=None,
    depth_range=None,
    bgr=False,
    want_semantic=False,
    want_points=False,
    want_source=False,
    model_only=False,
):
    """Checks one frame (ValueError naming the argument) and returns (fill the header, write
    the payload, payload length) for a request or a streamed frame."""
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: {rgb.dtype} array of shape {rgb.shape}; expected H x W x 3 uint8")
    height, width = rgb.shape[:2]
    if depth.shape != (height, width):
        raise ValueError(
            f"depth: shape {depth.shape}, but rgb is {height} x {width}; depth must be aligned to colour"
        )
    if depth.dtype == np.uint16:
        if depth_scale is None:
            raise ValueError(
                "depth_scale: required for uint16 depth, in metres per unit "
                "(0.001 for millimetres / RealSense D400, 0.00025 for L515)"
            )
        encoding, scale = p.DEPTH_U16_SCALED, float(depth_scale)
    elif depth.dtype == np.float32:
        if depth_scale is not None:
            raise ValueError(
                "depth_scale: float32 depth is already metres; pass depth_scale only with uint16 depth"
            )
        encoding, scale = p.DEPTH_F32_METRES, 0.0
    else:
        raise ValueError(
            f"depth: dtype {depth.dtype}; expected uint16 (with depth_scale) or float32 metres"
        )
    intrinsics = _intrinsics(K) if K is not None else None
    if want_points and intrinsics is None:
        raise ValueError("K: required when want_points=True")
    preset, lo, hi = 0, 0.0, 0.0
    if isinstance(depth_range, str):
        if depth_range.lower() not in p.RANGE_PRESETS or depth_range.lower() == "explicit":
            names = ", ".join(k for k in p.RANGE_PRESETS if k != "explicit")
            raise ValueError(f"depth_range: '{depth_range}' is not one of {names}, or (min_m, max_m)")
        preset = p.RANGE_PRESETS[depth_range.lower()]
    elif depth_range is not None:
        lo, hi = (float(v) for v in depth_range)
        preset = p.RANGE_PRESETS["explicit"]

    depth_offset, depth_len, total = p.request_layout(width, height, encoding)

    def fill(h):
        h.kind = p.KIND_COMPLETE
        h.width, h.height = width, height
        h.color_encoding = p.COLOR_BGR8 if bgr else p.COLOR_RGB8
        h.depth_encoding = encoding
        h.depth_scale_m_per_unit = scale
        h.range_preset, h.range_min_m, h.range_max_m = preset, lo, hi
        if intrinsics is not None:
            h.fx, h.fy, h.cx, h.cy = intrinsics
            h.flags |= p.FLAG_HAS_INTRINSICS
        if want_semantic:
            h.flags |= p.FLAG_WANT_SEMANTIC
        if want_points:
            h.flags |= p.FLAG_WANT_POINTS
        if want_source:
            h.flags |= p.FLAG_WANT_SOURCE
        if model_only:
            h.flags |= p.FLAG_MODEL_ONLY

    def write(buf: np.ndarray):
        np.copyto(buf[: width * height * 3].reshape(height, width, 3), rgb)
        buf[width * height * 3 : depth_offset] = 0
        dst = buf[depth_offset : depth_offset + depth_len].view(depth.dtype).reshape(height, width)
        np.copyto(dst, depth)

    return fill, write, total


class Completed:
    """The daemon's answer. Arrays are views on shared memory unless `copy=True` was passed.

    depth: H x W float32 metres, NaN where nothing could be filled.
    class_map: H x W uint8 (0 background, 1 diffuse, 2 transparent, 3 specular), if asked.
    points: N x 3 float32 metres (N = H*W, row-major; x right, y down, z forward), NaN where
        no depth.
    source_map: H x W uint8: 0 the sensor's depth kept, 1 the model's, 2 a classical
        fill.
    timings_us: daemon stage timings plus the client's round trip, in microseconds.
    depth_range_m: the (min, max) metres the model normalised the depth into.
    frame_seq: the camera frame counter, echoed (streaming mode).
    warning: the daemon's warning about the input (a depth scale that looks wrong), or None.
    """

    _ARRAYS = ("depth", "class_map", "points", "source_map")

    def __init__(
        self, arrays: dict, timings_us: dict, request_id: int, depth_range_m, lease, frame_seq=0
    ):
        self._arrays = arrays
        self._lease = lease
        self.timings_us = timings_us
        self.request_id = request_id
        self.depth_range_m = depth_range_m
        self.frame_seq = frame_seq
        self.warning = None

    def __getattr__(self, name):
        if name in Completed._ARRAYS:
            arrays = self.__dict__.get("_arrays")
            if arrays is None:
                raise AnswerReleased(
                    f"Completed.{name}: this answer was released; keep a copy "
                    f"(np.copy(done.{name}) before release(), or complete(..., copy=True))"
                )
            return arrays[name]
        raise AttributeError(name)

    def _copy_arrays(self) -> None:
        self._arrays = {k: None if a is None else a.copy() for k, a in self._arrays.items()}
        self._lease = None

    def release(self) -> None:
        """Gives the answer back. `done.depth` etc. raise `AnswerReleased` after this; an
        array taken before keeps its own answer's memory borrowed until it is dropped."""
        self._arrays = None
        self._lease = None

    def __enter__(self) -> "Completed":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        state = "released" if self._arrays is None else "held"
        return f"Completed(request_id={self.request_id}, {state}, timings_us={self.timings_us})"


def _completed(response, round_trip_us: float, copy: bool, held: list) -> Completed:
    """A `Completed` on `response` (an iceoryx2 response or subscriber sample), or the
    exception of its error status. `held` counts the answers still borrowed."""
    h = response.user_header().contents
    if h.status != 0:
        message = h.error_message.decode("utf-8", "replace")
        response.delete()
        raise rejection(h.status, message)
    w, ht = h.width, h.height
    has_class = bool(h.sections & p.SECTION_CLASS_MAP)
    has_points = bool(h.sections & p.SECTION_POINTS)
    if h.sections & p.SECTION_SOURCE_MAP:
        class_offset, points_offset, source_offset, total = p.response_layout(
            w, ht, has_class, has_points, source=True
        )
    else:
        class_offset, points_offset, total = p.response_layout(w, ht, has_class, has_points)
        source_offset = None
    t = h.timings
    timings = dict(
        queue_wait=t.queue_wait_us,
        preprocess=t.preprocess_us,
        model=t.model_us,
        postprocess=t.postprocess_us,
        round_trip=round_trip_us,
    )
    request_id, frame_seq = h.request_id, h.frame_seq
    depth_range = (h.range_min_m, h.range_max_m) if h.range_max_m > h.range_min_m else None
    lease = _Lease(response, held)
    buf = _view(response.payload_ptr, total, lease)
    arrays = dict(
        depth=buf[: w * ht * 4].view(np.float32).reshape(ht, w),
        class_map=None
        if class_offset is None
        else buf[class_offset : class_offset + w * ht].reshape(ht, w),
        points=None
        if points_offset is None
        else buf[points_offset : points_offset + w * ht * 12].view(np.float32).reshape(w * ht, 3),
        source_map=None
        if source_offset is None
        else buf[source_offset : source_offset + w * ht].reshape(ht, w),
    )
    del buf
    result = Completed(arrays, timings, request_id, depth_range, lease, frame_seq)
    if h.warnings:
        result.warning = h.error_message.decode("utf-8", "replace")
    del lease
    if copy:
        result._copy_arrays()
    return result


class Client:
    """A connection to one didsee daemon (one per thread or process)."""

    def __init__(
        self, service: str = p.DEFAULT_SERVICE, timeout: float = 60.0, spin: float = 0.0005
    ):
        if not timeout > 0:
            raise ValueError(f"timeout: {timeout}; must be a positive number of seconds")
        if not 0 <= spin <= 0.1:
            raise ValueError(f"spin: {spin}; must be between 0 and 0.1 seconds")
        self.service = service
        self.timeout = float(timeout)
        # Seconds to poll for an answer before sleeping on the reply event: an answer
        # that comes within it costs no wake-up.
        self.spin = float(spin)
        self._next_id = random.getrandbits(62) | 1
        self._conn = None
        # Answers of this client whose shared memory is still borrowed.
        self._held = [0]
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self._connect()

    # -- connection ----------------------------------------------------------------------

    def _unavailable(self, reason: str) -> DaemonUnavailable:
        return DaemonUnavailable(
            f"no didsee daemon is serving '{self.service}': {reason} "
            f"(start one with `didsee serve --service {self.service}`)"
        )

    def _connect(self) -> None:
        if self._conn is not None:
            return
        node = (
            iox2.NodeBuilder.new()
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        try:
            service = (
                node.service_builder(iox2.ServiceName.new(self.service))
                .request_response(_U8_SLICE, _U8_SLICE)
                .request_header(p.RequestHeader)
                .response_header(p.ResponseHeader)
                .open()
            )
        except Exception as e:  # iceoryx2 raises its own exception types
            raise self._unavailable(f"cannot open the service ({e!r})") from None
        if service.dynamic_config.number_of_servers == 0:
            raise self._unavailable("the service exists but no daemon is attached")
        try:
            wake = (
                node.service_builder(iox2.ServiceName.new(self.service + "/wake"))
                .event()
                .open()
            )
            reply = (
                node.service_builder(iox2.ServiceName.new(self.service + "/reply"))
                .event()
                .open()
            )
        except Exception as e:
            raise self._unavailable(f"cannot open its events ({e!r})") from None
        port = (
            service.client_builder()
            .initial_max_slice_len(p.request_layout(640, 480, p.DEPTH_F32_METRES)[2])
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        # The listener exists before the first request, so the daemon's wake-up is never lost.
        listener = reply.listener_builder().create()
        notifier = wake.notifier_builder().create()
        self._conn = dict(
            node=node,
            service=service,
            wake_service=wake,
            reply_service=reply,
            port=port,
            listener=listener,
            notifier=notifier,
            listener_id=int(listener.id.value),
        )

    def _drop_connection(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            # A daemon that was killed still looks registered until its resources are removed.
            conn["node"].try_cleanup_dead_nodes()

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            for key in ("notifier", "listener", "port"):
                conn[key].delete()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- requests ------------------------------------------------------------------------

    def _send(self, header_fill, payload_len: int, write_payload):
        """Loans, fills, sends and wakes the daemon; returns (pending, request_id, t0)."""
        self._connect()
        conn = self._conn
        request_id = self._next_id
        self._next_id += 1
        request = conn["port"].loan_slice_uninit(payload_len)
        h = _new_header(request, request_id)
        h.reply_listener_lo = conn["listener_id"] & 0xFFFF_FFFF_FFFF_FFFF
        h.reply_listener_hi = conn["listener_id"] >> 64
        header_fill(h)
        write_payload(_view(request.payload_ptr, payload_len))
        t0 = time.perf_counter()
        pending = request.assume_init().send()
        if pending.number_of_server_connections == 0:
            self._drop_connection()
            raise self._unavailable("no daemon received the request")
        conn["notifier"].notify()
        return pending, request_id, t0

    def _wait(self, pending, request_id: int, t0: float):
        deadline = t0 + self.timeout
        listener = self._conn["listener"]
        spin_until = min(time.perf_counter() + self.spin, deadline)
        while time.perf_counter() < spin_until:
            response = self._receive(pending, request_id)
            if response is not None:
                return response
            os.sched_yield()
        while True:
            response = self._receive(pending, request_id)
            if response is not None:
                return response
            if not pending.is_connected:
                response = self._receive(pending, request_id)
                if response is not None:
                    return response
                self._drop_connection()
                raise self._unavailable("the daemon dropped the request without answering")
            left = deadline - time.perf_counter()
            if left <= 0:
                self._drop_connection()
                raise DaemonTimeout(
                    f"the daemon on '{self.service}' did not answer within {self.timeout} s"
                )
            _interruptible_wait(listener, min(left, 0.2))

    def _receive(self, pending, request_id: int):
        while True:
            try:
                response = pending.receive()
            except iox2.ReceiveError as e:
                if "ExceedsMaxBorrows" not in repr(e):
                    raise
                raise TooManyAnswersHeld(
                    f"{self._held[0]} answers of this client still hold shared memory, the most "
                    "iceoryx2 lends one client: release() each Completed (or use `with`), drop "
                    "or np.copy() the arrays you keep, or pass copy=True"
                ) from None
            if response is None:
                return None
            if response.user_header().contents.request_id == request_id:
                return response
            # An answer meant for a crashed client whose slot this one took: not ours.
            response.delete()

    def complete(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        *,
        depth_scale: float | None = None,
        K=None,
        depth_range=None,
        bgr: bool = False,
        want_semantic: bool = False,
        want_points: bool = False,
        want_source: bool = False,
        model_only: bool = False,
        copy: bool = False,
    ) -> Completed:
        """Completes one frame.

        rgb: H x W x 3 uint8 (RGB, or BGR with `bgr=True`).
        depth: H x W uint16 with `depth_scale` metres per unit (RealSense: 0.001), or float32
            metres (ROS 32FC1); 0 / NaN = missing.
        K: 3x3 camera matrix or (fx, fy, cx, cy) in pixels; needed for `want_points`.
        depth_range: (min_m, max_m) or a preset name: transcg, clearpose, dreds, std, auto.
        want_source: also return the per-pixel source map (`Completed.source_map`).
        model_only: the network's own depth everywhere instead of the default fusion, which
            keeps the sensor's depth where it is valid on an opaque surface.
        """
        fill, write, total = _frame_request(
            rgb,
            depth,
            depth_scale=depth_scale,
            K=K,
            depth_range=depth_range,
            bgr=bgr,
            want_semantic=want_semantic,
            want_points=want_points,
            want_source=want_source,
            model_only=model_only,
        )
        pending, request_id, t0 = self._send(fill, total, write)
        response = self._wait(pending, request_id, t0)
        round_trip_us = (time.perf_counter() - t0) * 1e6
        return _completed(response, round_trip_us, copy, self._held)

    def status(self) -> dict:
        """The daemon's state (backend, clients, counters) as a dict."""

        def fill(h):
            h.kind = p.KIND_STATUS

        pending, request_id, t0 = self._send(fill, 0, lambda buf: None)
        response = self._wait(pending, request_id, t0)
        h = response.user_header().contents
        try:
            if h.status != 0:
                raise rejection(h.status, h.error_message.decode("utf-8", "replace"))
            n = response.payload().len()
            return json.loads(bytes(_view(response.payload_ptr, n)))
        finally:
            response.delete()
