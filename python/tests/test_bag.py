"""`didsee bag` on a rosbag2 recording made by another tool (rosbags, pure Python), read back
with the standard ROS 2 message definitions of rosbags' Humble type store."""

import subprocess

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import Reader, StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from conftest import didsee_bin  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
Image = TS.types["sensor_msgs/msg/Image"]
CameraInfo = TS.types["sensor_msgs/msg/CameraInfo"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
String = TS.types["std_msgs/msg/String"]
RegionOfInterest = TS.types["sensor_msgs/msg/RegionOfInterest"]

W, H, FRAMES = 64, 48, 5
COLOUR, DEPTH = "/cam/color/image_raw", "/cam/depth/image_rect_raw"
INFO = "/cam/depth/camera_info"
K = np.array([50.0, 0, 32.0, 0, 50.0, 24.0, 0, 0, 1])


def header(ns: int) -> object:
    return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="cam_optical")


def frame(i: int):
    """A table at 0.8 m with a hole (a glass) that moves; BGR colour, padded depth rows."""
    yy, xx = np.mgrid[0:H, 0:W]
    glass = (xx - 20 - 3 * i) ** 2 + (yy - 24) ** 2 < 8**2
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[...] = (80, 120, 150)
    bgr[glass] = (230, 210, 200)
    mm = np.full((H, W), 800, np.uint16) + (xx % 7).astype(np.uint16)
    mm[glass] = 0
    padded = np.zeros((H, W + 4), np.uint16)  # step 136 bytes: rows padded as some drivers do
    padded[:, :W] = mm
    return bgr, mm, padded


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("bag") / "rec"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_colour = w.add_connection(COLOUR, Image.__msgtype__, typestore=TS)
        c_depth = w.add_connection(DEPTH, Image.__msgtype__, typestore=TS)
        c_info = w.add_connection(INFO, CameraInfo.__msgtype__, typestore=TS)
        c_log = w.add_connection("/notes", String.__msgtype__, typestore=TS)
        for i in range(FRAMES):
            t = 1_700_000_000 * 10**9 + i * 33_333_333
            bgr, _, padded = frame(i)
            info = CameraInfo(
                header=header(t), height=H, width=W, distortion_model="plumb_bob",
                d=np.zeros(5), k=K, r=np.eye(3).ravel(), p=np.zeros(12),
                binning_x=0, binning_y=0,
                roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            colour = Image(header=header(t), height=H, width=W, encoding="bgr8", is_bigendian=0,
                           step=3 * W, data=bgr.ravel())
            depth = Image(header=header(t + 2_000_000), height=H, width=W, encoding="16UC1",
                          is_bigendian=0, step=2 * (W + 4), data=padded.view(np.uint8).ravel())
            w.write(c_info, t, TS.serialize_cdr(info, CameraInfo.__msgtype__))
            w.write(c_colour, t + 1000, TS.serialize_cdr(colour, Image.__msgtype__))
            w.write(c_depth, t + 3_000_000, TS.serialize_cdr(depth, Image.__msgtype__))
            w.write(c_log, t + 4_000_000, TS.serialize_cdr(String(data=f"frame {i}"), String.__msgtype__))
    return path


def read(path):
    with Reader(path) as r:
        return [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in r.messages()]


def test_a_recording_from_another_tool_round_trips(recording, tmp_path):
    out = tmp_path / "out.mcap"
    p = subprocess.run(
        [didsee_bin(), "bag", str(recording), "--backend", "fill", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"paired {FRAMES}, completed {FRAMES}" in p.stdout

    before, after = read(recording), read(out)
    completed = "/cam/depth/completed"
    copied = [m for m in after if not m[0].startswith(completed)]
    assert sorted(copied) == sorted(before), "every input message, unchanged"

    depth_in = [TS.deserialize_cdr(raw, t) for topic, t, _, raw in before if topic == DEPTH]
    depth_out = [(lt, TS.deserialize_cdr(raw, t)) for topic, t, lt, raw in after if topic == completed]
    clouds = [TS.deserialize_cdr(raw, t) for topic, t, _, raw in after
              if topic == completed + "/points"]
    assert len(depth_out) == len(clouds) == FRAMES
    for i, (din, (log_time, dout), cloud) in enumerate(zip(depth_in, depth_out, clouds)):
        assert (dout.encoding, dout.width, dout.height, dout.step) == ("32FC1", W, H, 4 * W)
        assert dout.header.stamp == din.header.stamp and dout.header.frame_id == "cam_optical"
        z = np.frombuffer(dout.data.tobytes(), "<f4").reshape(H, W)
        _, mm, _ = frame(i)
        valid = mm > 0
        assert np.all(np.isfinite(z)), "every hole filled"
        np.testing.assert_array_equal(z[valid], (mm[valid] * np.float32(1e-3)).astype(np.float32))
        # The cloud: standard PointCloud2 fields, z is the completed depth, rgb from bgr8.
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]
        assert (cloud.width, cloud.height, cloud.point_step) == (W, H, 16)
        pts = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(H, W, 4)
        np.testing.assert_array_equal(pts[..., 2], z)
        u = 10
        np.testing.assert_allclose(pts[0, u, 0], (u - K[2]) * z[0, u] / K[0], rtol=1e-6)
        rgb = pts[..., 3].copy().view("<u4")
        assert rgb[0, 0] == (150 << 16) | (120 << 8) | 80
