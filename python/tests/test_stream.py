"""Python streaming against `didsee serve --stream`: a publisher, two subscribers, a late one,
a bad frame."""

import os
import time

import numpy as np
import pytest

import didsee_client as dc
from conftest import Daemon

H, W = 24, 32


def frame_of(seq: int):
    """A frame whose depth encodes its sequence number (millimetres)."""
    rgb = np.full((H, W, 3), seq % 256, np.uint8)
    depth = np.full((H, W), 400 + seq, np.uint16)
    return rgb, depth


@pytest.fixture(scope="module")
def stream():
    topic = f"didsee-pytest/{os.getpid()}/camera"
    d = Daemon(f"didsee-pytest/{os.getpid()}/stream", "--stream", topic)
    yield d, topic
    d.stop()


def check(done, seen: list):
    """The answer is its own frame's (untorn), in order."""
    want = np.float32(400 + done.frame_seq) * np.float32(0.001)
    assert np.all(done.depth == want), (done.frame_seq, done.depth[0, 0])
    assert not seen or done.frame_seq > seen[-1]
    seen.append(done.frame_seq)


def test_a_publisher_and_two_subscribers(stream):
    daemon, topic = stream
    subs = [dc.CompletedSubscriber(topic), dc.CompletedSubscriber(topic)]
    seen = [[], []]
    with dc.FramePublisher(topic) as camera:
        for _ in range(30):
            seq = camera.publish(*frame_of(camera._next_seq), depth_scale=0.001)
            for sub, got in zip(subs, seen):
                # 30 Hz camera: take what the daemon completed since the last frame.
                done = sub.next_newest(1.0)
                if done is not None:
                    with done:
                        check(done, got)
            time.sleep(1 / 30)
        assert seq == 30
        # Newest frame wins: the last frame is always delivered.
        for sub, got in zip(subs, seen):
            while got[-1] != 30:
                with sub.next(5.0) as done:
                    check(done, got)
    for got in seen:
        assert len(got) >= 10, got
    for sub in subs:
        sub.close()


def test_a_late_subscriber_sees_only_new_frames(stream):
    daemon, topic = stream
    with dc.FramePublisher(topic) as camera:
        camera.publish(*frame_of(500), depth_scale=0.001, frame_seq=500)
        time.sleep(0.3)
        late = dc.CompletedSubscriber(topic)
        assert late.next_newest(0.3) is None  # history 0: nothing from before it came
        camera.publish(*frame_of(501), depth_scale=0.001, frame_seq=501)
        with late.next(5.0, copy=True) as done:
            assert done.frame_seq == 501
        late.close()


def test_a_bad_frame_is_the_status_exception_and_not_counted_completed(stream):
    daemon, topic = stream
    with dc.Client(daemon.service) as c:
        before = c.status()
    sub = dc.CompletedSubscriber(topic)
    with dc.FramePublisher(topic) as camera:
        camera.publish(*frame_of(700), depth_scale=5.0, frame_seq=700)
        with pytest.raises(dc.InvalidDepthScale, match="depth_scale"):
            sub.next(5.0)
        camera.publish(*frame_of(701), depth_scale=0.001, frame_seq=701)
        with sub.next(5.0) as done:
            check(done, [])
    with dc.Client(daemon.service) as c:
        after = c.status()
    assert after["stream_frames_rejected"] == before["stream_frames_rejected"] + 1
    assert after["stream_frames_completed"] == before["stream_frames_completed"] + 1
    sub.close()
    with pytest.raises(ValueError, match="frame_seq"):
        dc.FramePublisher(topic).publish(*frame_of(1), depth_scale=0.001, frame_seq=0)


def test_a_camera_that_created_the_events_with_defaults_still_streams():
    import iceoryx2 as iox2

    topic = f"didsee-pytest/{os.getpid()}/early-camera"
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    early = node.service_builder(iox2.ServiceName.new(f"{topic}/ready")).event().create()
    d = Daemon(f"didsee-pytest/{os.getpid()}/early", "--stream", topic)
    try:
        with dc.FramePublisher(topic) as camera, dc.CompletedSubscriber(topic) as sub:
            camera.publish(*frame_of(9), depth_scale=0.001, frame_seq=9)
            with sub.next(5.0) as done:
                check(done, [])
    finally:
        d.stop()
        del early


def test_a_held_frame_does_not_stop_next_newest_skipping_to_the_newest(stream):
    """One frame kept, two more buffered: `next_newest` has to drop the older buffered one to
    borrow the newer (the stream lends each subscriber two), not report too many held."""
    daemon, topic = stream
    with (
        dc.FramePublisher(topic) as camera,
        dc.CompletedSubscriber(topic) as sub,
        dc.CompletedSubscriber(topic) as watch,
    ):
        seen = []
        for seq in (800, 801, 802):
            camera.publish(*frame_of(seq), depth_scale=0.001, frame_seq=seq)
            # The watcher sees each completed frame, so `sub` has it buffered too.
            with watch.next(5.0) as done:
                check(done, seen)
            if seq == 800:
                kept = sub.next(5.0)
        with sub.next(5.0) as newest:
            assert newest.frame_seq == 802
        check(kept, [])
        kept.release()


def test_holding_too_many_completed_frames_is_the_clients_own_error(stream):
    daemon, topic = stream
    sub = dc.CompletedSubscriber(topic)
    held = []
    with dc.FramePublisher(topic) as camera:
        with pytest.raises(dc.TooManyAnswersHeld, match="release"):
            for seq in range(900, 910):
                camera.publish(*frame_of(seq), depth_scale=0.001, frame_seq=seq)
                done = sub.next_newest(5.0)
                if done is not None:
                    held.append(done)
        assert len(held) >= 1
        held.clear()
        # Released, the subscriber receives again (older buffered frames first, then 950).
        camera.publish(*frame_of(950), depth_scale=0.001, frame_seq=950)
        got = []
        while not got or got[-1] != 950:
            with sub.next(5.0) as done:
                check(done, got)
    sub.close()
