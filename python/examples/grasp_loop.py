"""Sketch of a grasp loop: camera frame in, completed coloured cloud out, timings printed.

    didsee serve &
    python python/examples/grasp_loop.py

Replace `camera_frame()` with your driver (pyrealsense2: `np.asanyarray(depth_frame.get_data())`
is uint16 with `depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()`;
ROS: 16UC1 is millimetres, 32FC1 is metres; CameraInfo.k gives K).
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import didsee_client as dc  # noqa: E402

W, H = 640, 480
K = dc.intrinsics_from_camera_info([615.0, 0, 320.0, 0, 615.0, 240.0, 0, 0, 1])


def camera_frame(t: int):
    """A synthetic D435-like frame: a table at 0.8 m with a glass-shaped hole."""
    rgb = np.full((H, W, 3), (150, 120, 80), np.uint8)
    depth = np.full((H, W), 800, np.uint16)
    yy, xx = np.mgrid[0:H, 0:W]
    glass = (xx - 320 - 20 * np.sin(t / 5)) ** 2 + (yy - 240) ** 2 < 60**2
    rgb[glass] = (200, 210, 230)
    depth[glass & ((xx + yy) % 3 != 0)] = 0
    return rgb, depth, 0.001


def plan_grasp(points: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Stand-in for GraspNet / AnyGrasp: the highest point of the cloud (smallest z)."""
    return points[np.argmin(points[:, 2])]


def main(service: str = "didsee/depth", frames: int = 20) -> None:
    with dc.Client(service, timeout=10) as client:
        for t in range(frames):
            rgb, depth, scale = camera_frame(t)
            t0 = time.perf_counter()
            with client.complete(rgb, depth, depth_scale=scale, K=K, depth_range="transcg") as r:
                points, colors = dc.depth_to_point_cloud(r.depth, K, rgb)
            grasp = plan_grasp(points, colors)
            ms = (time.perf_counter() - t0) * 1e3
            tm = r.timings_us
            print(
                f"frame {t}: {len(points)} points, grasp at {np.round(grasp, 3)} m; "
                f"{ms:.1f} ms total (daemon model {tm['model']} us, round trip {tm['round_trip']:.0f} us)"
            )


if __name__ == "__main__":
    main(*sys.argv[1:2])
