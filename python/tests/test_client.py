"""The Python client against the real daemon."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import didsee_client as dc
from didsee_client import protocol as p


def frame(h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    depth_mm = (400 + (np.arange(h * w).reshape(h, w) * 7 + seed * 31) % 1000).astype(np.uint16)
    holes = np.zeros((h, w), bool)
    holes[10:20, 20:30] = True
    holes[::7, ::5] = True
    depth_mm[holes] = 0
    return rgb, depth_mm, holes


def test_realsense_u16_keeps_valid_depth_and_fills_holes(daemon):
    rgb, depth_mm, holes = frame()
    with dc.Client(daemon.service, timeout=10) as c:
        r = c.complete(rgb, depth_mm, depth_scale=0.001)
        assert r.depth.dtype == np.float32 and r.depth.shape == depth_mm.shape
        want = depth_mm.astype(np.float32) * np.float32(0.001)
        assert np.array_equal(r.depth[~holes], want[~holes])
        filled = r.depth[holes]
        assert np.all(np.isfinite(filled)) and np.all((filled >= 0.4) & (filled <= 1.4))
        assert set(r.timings_us) == {"queue_wait", "preprocess", "model", "postprocess", "round_trip"}
        r.release()


def test_float_depth_with_nan_holes_ros_32fc1(daemon):
    rgb, depth_mm, holes = frame(seed=3)
    depth_m = depth_mm.astype(np.float32) / 1000
    depth_m[holes] = np.nan
    with dc.Client(daemon.service) as c:
        r = c.complete(rgb, depth_m, copy=True)
    assert np.array_equal(r.depth[~holes], depth_m[~holes])
    assert np.all(np.isfinite(r.depth))


def test_bgr_input_and_strided_views_give_the_same_answer(daemon):
    rgb, depth_mm, _ = frame(seed=5)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    with dc.Client(daemon.service) as c:
        a = c.complete(rgb, depth_mm, depth_scale=0.001, copy=True)
        b = c.complete(bgr, depth_mm, depth_scale=0.001, bgr=True, copy=True)
        # OpenCV users pass channel-flipped views: not contiguous, still accepted.
        v = c.complete(bgr[..., ::-1], depth_mm, depth_scale=0.001, copy=True)
    assert np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.depth, v.depth)


def test_points_and_intrinsics_conventions(daemon):
    rgb, depth_mm, _ = frame(seed=7)
    K = np.array([[500.0, 0, 32.0], [0, 510.0, 24.0], [0, 0, 1]])
    with dc.Client(daemon.service) as c:
        r = c.complete(rgb, depth_mm, depth_scale=0.001, K=K, want_points=True, copy=True)
        r2 = c.complete(rgb, depth_mm, depth_scale=0.001, K=(500.0, 510.0, 32.0, 24.0), want_points=True, copy=True)
    assert r.points.shape == (48 * 64, 3)
    v, u = 40, 50
    z = r.depth[v, u]
    np.testing.assert_allclose(r.points[v * 64 + u], [(u - 32) * z / 500, (v - 24) * z / 510, z], rtol=1e-6)
    assert np.array_equal(r.points, r2.points)
    pts, cols = dc.depth_to_point_cloud(r.depth, K, rgb)
    assert pts.shape == (48 * 64, 3) and cols.shape == (48 * 64, 3) and cols.max() <= 1.0
    np.testing.assert_allclose(pts, r.points, rtol=1e-6)


def test_error_statuses_become_exceptions_and_daemon_keeps_serving(daemon):
    with dc.Client(daemon.service) as c:
        with pytest.raises(dc.InvalidDimensions, match="width: 5000"):
            c.complete(np.zeros((1, 5000, 3), np.uint8), np.zeros((1, 5000), np.float32))
        rgb, depth_mm, _ = frame()
        with pytest.raises(dc.InvalidIntrinsics, match="fx: NaN") as e:
            c.complete(rgb, depth_mm, depth_scale=0.001, K=(float("nan"), 1, 1, 1))
        # A traceback shows "InvalidIntrinsics: fx: NaN ...", the class name once.
        assert str(e.value).startswith("fx: NaN") and e.value.status == 6
        with pytest.raises(dc.InvalidDepthScale):
            c.complete(rgb, depth_mm, depth_scale=5.0)
        with pytest.raises(dc.InvalidDepthRange):
            c.complete(rgb, depth_mm, depth_scale=0.001, depth_range=(2.0, 1.0))
        assert isinstance(dc.InvalidDimensions("x"), dc.RequestRejected)
        c.complete(rgb, depth_mm, depth_scale=0.001, copy=True)
        s = c.status()
        assert s["requests_rejected"] >= 4 and s["backend"] == "fill"


def test_client_side_checks_name_the_argument(daemon):
    rgb, depth_mm, _ = frame()
    with dc.Client(daemon.service) as c:
        with pytest.raises(ValueError, match="depth_scale: required"):
            c.complete(rgb, depth_mm)
        with pytest.raises(ValueError, match="already metres"):
            c.complete(rgb, depth_mm.astype(np.float32), depth_scale=0.001)
        with pytest.raises(ValueError, match="dtype float64"):
            c.complete(rgb, depth_mm.astype(np.float64))
        with pytest.raises(ValueError, match="aligned"):
            c.complete(rgb, depth_mm[:10])
        with pytest.raises(ValueError, match="depth_range"):
            c.complete(rgb, depth_mm, depth_scale=0.001, depth_range="kitchen")
        with pytest.raises(ValueError, match="K: required"):
            c.complete(rgb, depth_mm, depth_scale=0.001, want_points=True)


def test_presets_resolve_to_the_paper_ranges(daemon):
    rgb, depth_mm, _ = frame()
    with dc.Client(daemon.service) as c:
        r = c.complete(rgb, depth_mm, depth_scale=0.001, depth_range="transcg", copy=True)
    assert r.depth_range_m == pytest.approx((0.3, 1.5))


def test_two_python_processes_at_once(daemon):
    script = Path(__file__).with_name("worker.py")
    procs = [
        subprocess.Popen([sys.executable, str(script), daemon.service, str(seed), "30"],
                         stdout=subprocess.PIPE, text=True)
        for seed in (11, 12)
    ]
    for proc in procs:
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0, out
        assert "ok 30" in out


def test_missing_daemon_is_a_clear_error():
    with pytest.raises(dc.DaemonUnavailable, match="no didsee daemon is serving"):
        dc.Client(f"didsee-pytest/{os.getpid()}/nobody")


def test_helpers():
    mm = dc.depth_to_mm_u16(np.array([0.5, np.nan, -1.0, 70.0, 1.2345], np.float32))
    assert mm.tolist() == [500, 0, 0, 65535, 1234]
    K = dc.intrinsics_from_camera_info([600, 0, 320, 0, 601, 240, 0, 0, 1])
    assert K[1, 1] == 601 and K[0, 2] == 320
    with pytest.raises(ValueError, match="9"):
        dc.intrinsics_from_camera_info([1, 2, 3])


def test_protocol_layout_matches_the_document():
    import ctypes

    assert ctypes.sizeof(p.RequestHeader) == 104 and ctypes.alignment(p.RequestHeader) == 8
    assert ctypes.sizeof(p.ResponseHeader) == 240
    assert p.RequestHeader.frame_seq.offset == 88
    assert p.ResponseHeader.timings.offset == 48
    assert p.ResponseHeader.error_message.offset == 80
    assert p.request_layout(5, 3, p.DEPTH_F32_METRES) == (64, 60, 124)
    assert p.response_layout(5, 3, True, True) == (64, 128, 308)
    assert p.response_layout(5, 3, True, True, source=True) == (64, 128, 320, 335)


def test_an_interrupted_wait_is_retried_other_wait_errors_are_not():
    import iceoryx2 as iox2
    from didsee_client.client import _interruptible_wait

    class Listener:
        def __init__(self, error):
            self.error, self.calls = error, 0

        def timed_wait(self, _duration):
            self.calls += 1
            raise self.error

    # SIGSTOP/SIGCONT interrupts the wait: it ends early, the caller's loop checks again.
    stopped = Listener(iox2.ListenerWaitError("InterruptSignal"))
    _interruptible_wait(stopped, 0.01)
    assert stopped.calls == 1
    broken = Listener(iox2.ListenerWaitError("InternalFailure"))
    with pytest.raises(iox2.ListenerWaitError):
        _interruptible_wait(broken, 0.01)


def test_a_released_answer_never_shows_another_answers_data(daemon):
    rgb, depth_mm, _ = frame()
    with dc.Client(daemon.service) as c:
        a = c.complete(rgb, np.full_like(depth_mm, 800), depth_scale=0.001)
        kept = a.depth
        a.release()
        with pytest.raises(dc.AnswerReleased, match="released"):
            a.depth
        b = c.complete(rgb, np.full_like(depth_mm, 1400), depth_scale=0.001)
        # The kept array still holds its own answer, not the next one.
        assert np.all(kept == np.float32(800) * np.float32(0.001))
        assert np.all(b.depth == np.float32(1400) * np.float32(0.001))
        b.release()
        del kept
        # Answers nobody keeps go back at once: a long loop never runs out.
        for _ in range(40):
            with c.complete(rgb, depth_mm, depth_scale=0.001) as r:
                assert r.depth.shape == depth_mm.shape


def test_holding_too_many_answers_is_the_clients_own_error(daemon):
    rgb, depth_mm, _ = frame()
    with dc.Client(daemon.service, timeout=10) as c:
        held = []
        with pytest.raises(dc.TooManyAnswersHeld, match="release"):
            for _ in range(64):
                held.append(c.complete(rgb, depth_mm, depth_scale=0.001))
        assert len(held) >= 1
        held.clear()
        r = c.complete(rgb, depth_mm, depth_scale=0.001, copy=True)
        assert r.depth.shape == depth_mm.shape


def test_a_depth_scale_that_looks_wrong_is_a_warning(daemon):
    rgb, depth_mm, _ = frame()
    with dc.Client(daemon.service) as c:
        ok = c.complete(rgb, depth_mm, depth_scale=0.001, copy=True)
        assert ok.warning is None
        # Millimetres read as 0.1 mm: the median lands at 0.09 m.
        r = c.complete(rgb, depth_mm, depth_scale=0.0001, copy=True)
    assert "depth scale" in r.warning and "0.0001" in r.warning, r.warning
