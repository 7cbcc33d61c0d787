"""A ROS 2 node that completes an RGB-D camera's depth through the didsee daemon.

Not run in this project's CI (ROS 2 cannot be installed there); it uses only rclpy,
message_filters, sensor_msgs and this package. With a RealSense driver started with
`align_depth.enable:=true`:

    didsee serve &
    python3 python/examples/ros2/didsee_node.py

It subscribes to colour, aligned depth and CameraInfo, pairs them by stamp
(ApproximateTimeSynchronizer, 10 ms, as `didsee bag --pair-tolerance-ms` does), and publishes
the completed depth (32FC1 metres, same header) on .../completed, beside the depth topic, so
that .../camera_info describes it.
"""

import numpy as np
import rclpy
from message_filters import ApproximateTimeSynchronizer, Subscriber
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

import didsee_client as dc

NS = "/camera/aligned_depth_to_color"


class DidseeNode(Node):
    def __init__(self):
        super().__init__("didsee")
        self.client = dc.Client("didsee/depth", timeout=5)
        self.pub = self.create_publisher(Image, f"{NS}/completed", 10)
        colour = Subscriber(self, Image, "/camera/color/image_raw")
        depth = Subscriber(self, Image, f"{NS}/image_raw")
        info = Subscriber(self, CameraInfo, f"{NS}/camera_info")
        self.sync = ApproximateTimeSynchronizer([colour, depth, info], 10, 0.010)
        self.sync.registerCallback(self.on_frame)

    def on_frame(self, colour: Image, depth: Image, info: CameraInfo):
        h, w = depth.height, depth.width
        rgb = np.frombuffer(colour.data, np.uint8).reshape(h, colour.step)[:, : 3 * w]
        rgb = rgb.reshape(h, w, 3)
        if depth.encoding == "16UC1":  # REP 118: millimetres
            d = np.frombuffer(depth.data, np.uint16).reshape(h, depth.step // 2)[:, :w]
            scale = 0.001
        else:  # 32FC1: metres
            d = np.frombuffer(depth.data, np.float32).reshape(h, depth.step // 4)[:, :w]
            scale = None
        try:
            with self.client.complete(
                rgb,
                d,
                depth_scale=scale,
                K=dc.intrinsics_from_camera_info(info.k),
                bgr=colour.encoding == "bgr8",
            ) as r:
                out = Image(
                    header=depth.header,  # same stamp and optical frame
                    height=h,
                    width=w,
                    encoding="32FC1",
                    is_bigendian=0,
                    step=4 * w,
                    data=r.depth.astype(np.float32).tobytes(),
                )
        except dc.DidseeError as e:  # a bad frame, or the daemon restarting
            self.get_logger().warning(f"frame {depth.header.stamp}: {e}")
            return
        self.pub.publish(out)


def main():
    rclpy.init()
    rclpy.spin(DidseeNode())


if __name__ == "__main__":
    main()
