"""Conversions robot code needs around a completed depth map."""

from __future__ import annotations

import numpy as np


def depth_to_mm_u16(depth_m: np.ndarray) -> np.ndarray:
    """float32 metres -> uint16 millimetres (ROS 16UC1, GraspNet); NaN / <= 0 -> 0, clipped at 65535."""
    d = np.asarray(depth_m, dtype=np.float32)
    mm = np.where(np.isfinite(d) & (d > 0), np.rint(d * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def intrinsics_from_camera_info(k) -> np.ndarray:
    """ROS sensor_msgs/CameraInfo `k` (9 values, row-major) -> 3x3 camera matrix."""
    k = np.asarray(k, dtype=np.float64)
    if k.size != 9:
        raise ValueError(f"k: {k.size} values; CameraInfo.k has 9 (row-major 3x3)")
    return k.reshape(3, 3)


def depth_to_point_cloud(depth_m: np.ndarray, K, rgb: np.ndarray | None = None):
    """Back-projects valid pixels: (points N x 3 float32 metres, colours N x 3 float64 in [0, 1]
    or None), the layout Open3D's PointCloud takes (`points`, `colors`). Optical frame: x right,
    y down, z forward; x = (u - cx) z / fx, y = (v - cy) z / fy."""
    from .client import _intrinsics

    fx, fy, cx, cy = _intrinsics(K)
    d = np.asarray(depth_m, dtype=np.float32)
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u]
    points = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1).astype(np.float32)
    colors = None
    if rgb is not None:
        colors = np.asarray(rgb)[v, u, :3].astype(np.float64) / 255.0
    return points, colors
