"""Streaming mode (`didsee serve --stream TOPIC`): a camera publishes frames, the daemon
completes the newest one, any number of subscribers read the completed frames.

The services are opened with the settings of docs/protocol.md ("Streaming mode"), the same ones
the Rust client and the daemon use, so whichever process starts first creates them.
"""

from __future__ import annotations

import ctypes
import time

import iceoryx2 as iox2
import numpy as np

from . import protocol as p
from .client import _completed, _delete_ports, _frame_request, _interruptible_wait, _new_header, _view
from .errors import DaemonTimeout, DidseeError, TooManyAnswersHeld

_U8_SLICE = iox2.Slice[ctypes.c_uint8]

# docs/protocol.md, "Streaming mode".
STREAM_MAX_NODES = 32
STREAM_MAX_SUBSCRIBERS = 16


def _node():
    return (
        iox2.NodeBuilder.new()
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def _event(node, name: str, as_it_is: bool = False):
    builder = node.service_builder(iox2.ServiceName.new(name)).event()
    if as_it_is:
        return builder.open()
    return (
        builder.max_notifiers(STREAM_MAX_NODES)
        .max_listeners(STREAM_MAX_NODES)
        .max_nodes(STREAM_MAX_NODES)
        .open_or_create()
    )


def _open(what: str, build, build_as_it_is):
    """The service with the settings of docs/protocol.md; one another process created with
    other settings is opened as it is; an error names the refused setting."""
    try:
        return build()
    except Exception as first:  # iceoryx2 raises its own exception types
        try:
            return build_as_it_is()
        except Exception:
            raise DidseeError(
                f"stream service {what} exists with settings didsee cannot use ({first!r}): "
                "another process created it with other settings; every peer must use those "
                'of docs/protocol.md ("Streaming mode")'
            ) from None


class FramePublisher:
    """Publishes camera frames on `topic`; a daemon started with `--stream TOPIC` completes
    the newest one. Takes the same arguments as `Client.complete`."""

    def __init__(self, topic: str):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.topic = topic
        self._node = _node()
        frames = lambda: (  # noqa: E731
            self._node.service_builder(iox2.ServiceName.new(topic))
            .publish_subscribe(_U8_SLICE)
            .user_header(p.RequestHeader)
        )
        self._frames = _open(
            f"'{topic}'",
            lambda: frames()
            .enable_safe_overflow(True)
            .subscriber_max_buffer_size(1)
            .history_size(0)
            .max_publishers(2)
            .max_subscribers(4)
            .max_nodes(STREAM_MAX_NODES)
            .open_or_create(),
            lambda: frames().open(),
        )
        ready = f"{topic}/ready"
        self._ready_service = _open(
            f"'{ready}'", lambda: _event(self._node, ready), lambda: _event(self._node, ready, True)
        )
        self._publisher = (
            self._frames.publisher_builder()
            .initial_max_slice_len(1)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .max_loaned_samples(2)
            .create()
        )
        self._ready = self._ready_service.notifier_builder().create()
        self._next_seq = 1

    def publish(self, rgb: np.ndarray, depth: np.ndarray, *, frame_seq: int | None = None, **options) -> int:
        """Publishes one frame (`rgb`, `depth` and keyword options as for `Client.complete`);
        returns its sequence number (`frame_seq`, or the next of a counter)."""
        fill, write, total = _frame_request(rgb, depth, **options)
        seq = self._next_seq if frame_seq is None else int(frame_seq)
        if seq <= 0:
            raise ValueError(f"frame_seq: {seq}; must be a positive frame counter")
        self._next_seq = seq + 1
        sample = self._publisher.loan_slice_uninit(total)
        h = _new_header(sample, seq)
        fill(h)
        h.frame_seq = seq
        write(_view(sample.payload_ptr, total))
        sample.assume_init().send()
        self._ready.notify()
        return seq

    def close(self) -> None:
        _delete_ports(self, ("_ready", "_publisher"))

    def __enter__(self) -> "FramePublisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CompletedSubscriber:
    """Receives the daemon's completed frames of `topic` as `Completed` answers (numpy views
    on shared memory, as `Client.complete` returns them; `frame_seq` says which frame)."""

    def __init__(self, topic: str):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.topic = topic
        self._node = _node()
        completed = lambda: (  # noqa: E731
            self._node.service_builder(iox2.ServiceName.new(f"{topic}/completed"))
            .publish_subscribe(_U8_SLICE)
            .user_header(p.ResponseHeader)
        )
        self._completed = _open(
            f"'{topic}/completed'",
            lambda: completed()
            .enable_safe_overflow(True)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .max_publishers(1)
            .max_subscribers(STREAM_MAX_SUBSCRIBERS)
            .max_nodes(STREAM_MAX_NODES)
            .open_or_create(),
            lambda: completed().open(),
        )
        ready = f"{topic}/completed/ready"
        self._ready_service = _open(
            f"'{ready}'", lambda: _event(self._node, ready), lambda: _event(self._node, ready, True)
        )
        self._subscriber = self._completed.subscriber_builder().create()
        self._listener = self._ready_service.listener_builder().create()
        self._held = [0]

    def _receive(self):
        try:
            return self._subscriber.receive()
        except iox2.ReceiveError as e:
            if "ExceedsMaxBorrows" not in repr(e):
                raise
            raise TooManyAnswersHeld(
                f"{self._held[0]} completed frames of this subscriber still hold shared memory, "
                "the most the stream lends one subscriber (2): release() each one (or use "
                "`with`), drop or np.copy() the arrays you keep, or pass copy=True"
            ) from None

    def next_newest(self, timeout: float, *, copy: bool = False):
        """The newest completed frame that arrived, waiting up to `timeout` seconds for one
        (older unread ones are skipped); None when none came. A frame the daemon refused
        raises its status's exception, as `Client.complete` does."""
        deadline = time.perf_counter() + timeout
        while True:
            newest = None
            while True:
                try:
                    sample = self._receive()
                except TooManyAnswersHeld:
                    if newest is None:
                        raise
                    # The older frame this loop holds is the borrow in the way: drop it and
                    # take the newer one (the caller holds fewer than the stream lends).
                    newest.delete()
                    newest = None
                    continue
                if sample is None:
                    break
                if newest is not None:
                    newest.delete()
                newest = sample
            if newest is not None:
                return _completed(newest, 0.0, copy, self._held)
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            _interruptible_wait(self._listener, min(left, 0.2))

    def next(self, timeout: float, *, copy: bool = False):
        """Like `next_newest`, but raises `DaemonTimeout` when nothing came."""
        done = self.next_newest(timeout, copy=copy)
        if done is None:
            raise DaemonTimeout(f"no completed frame on '{self.topic}/completed' within {timeout} s")
        return done

    def close(self) -> None:
        _delete_ports(self, ("_listener", "_subscriber"))

    def __enter__(self) -> "CompletedSubscriber":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
