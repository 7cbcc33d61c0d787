"""Streaming sketch: a camera publishes frames, the daemon completes the newest, this process
also subscribes to the results (another process would do that in a real robot).

    didsee serve --stream cam0 &
    python python/examples/stream.py cam0
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import didsee_client as dc  # noqa: E402

topic = sys.argv[1] if len(sys.argv) > 1 else "cam0"
H, W = 240, 320
rgb = np.full((H, W, 3), (150, 120, 80), np.uint8)
depth = np.full((H, W), 800, np.uint16)  # millimetres
depth[100:140, 140:180] = 0  # a hole where a glass would be

with dc.FramePublisher(topic) as camera, dc.CompletedSubscriber(topic) as results:
    for _ in range(30):
        seq = camera.publish(rgb, depth, depth_scale=0.001, K=(300.0, 300.0, 160.0, 120.0))
        done = results.next_newest(timeout=1.0)  # None if the daemon is still busy
        if done is not None:
            with done:  # newest frame wins: seq may be ahead of done.frame_seq
                print(f"sent {seq}, got {done.frame_seq}: centre {done.depth[120, 160]:.3f} m")
        time.sleep(1 / 30)
