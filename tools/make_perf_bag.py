"""A rosbag2 folder (MCAP storage) of N RealSense-like frames at 640x480, written by `rosbags`
(another tool than didsee's own writer), for timing `didsee bag`.

    python tools/make_perf_bag.py OUT_DIR N

Per frame: `rgb8` colour (random), `16UC1` depth in millimetres aligned to it (a slanted plane
at 0.8-1.1 m with five round holes) and a CameraInfo. Needs numpy and the `rosbags` pinned in
python/requirements-test.txt.
"""
import sys

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_HUMBLE)
Image = TS.types["sensor_msgs/msg/Image"]
CameraInfo = TS.types["sensor_msgs/msg/CameraInfo"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
ROI = TS.types["sensor_msgs/msg/RegionOfInterest"]
W, H = 640, 480


def header(ns):
    return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="camera_color_optical_frame")


def main(out, n):
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cc = w.add_connection("/camera/color/image_raw", Image.__msgtype__, typestore=TS)
        depth = "/camera/aligned_depth_to_color/image_raw"
        cd = w.add_connection(depth, Image.__msgtype__, typestore=TS)
        ci = w.add_connection("/camera/aligned_depth_to_color/camera_info", CameraInfo.__msgtype__, typestore=TS)
        for i in range(n):
            t = 1_700_000_000 * 10**9 + i * 33_333_333
            rgb = rng.integers(0, 255, (H, W, 3), np.uint8)
            mm = (800 + 300 * yy / H).astype(np.uint16)
            for _ in range(5):
                cx, cy, r = rng.integers(0, W), rng.integers(0, H), rng.integers(10, 60)
                mm[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = 0
            info = CameraInfo(
                header=header(t), height=H, width=W, distortion_model="plumb_bob", d=np.zeros(5),
                k=np.array([615.0, 0, 320, 0, 615, 240, 0, 0, 1]), r=np.eye(3).ravel(), p=np.zeros(12),
                binning_x=0, binning_y=0,
                roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            w.write(ci, t, TS.serialize_cdr(info, CameraInfo.__msgtype__))
            colour = Image(header=header(t), height=H, width=W, encoding="rgb8", is_bigendian=0,
                           step=3 * W, data=rgb.ravel())
            w.write(cc, t, TS.serialize_cdr(colour, Image.__msgtype__))
            d = Image(header=header(t + 1000), height=H, width=W, encoding="16UC1", is_bigendian=0,
                      step=2 * W, data=mm.view(np.uint8).ravel())
            w.write(cd, t + 1000, TS.serialize_cdr(d, Image.__msgtype__))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
