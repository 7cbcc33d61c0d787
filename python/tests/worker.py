"""A second Python process for test_two_python_processes_at_once: N checked round trips."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import didsee_client as dc  # noqa: E402

service, seed, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(seed)
with dc.Client(service, timeout=30) as c:
    for i in range(n):
        rgb = rng.integers(0, 255, (40, 56, 3), dtype=np.uint8)
        depth = (500 + (np.arange(40 * 56).reshape(40, 56) + seed * 100 + i) % 900).astype(np.uint16)
        depth[::9, ::4] = 0
        r = c.complete(rgb, depth, depth_scale=0.001)
        valid = depth > 0
        if not np.array_equal(r.depth[valid], depth[valid].astype(np.float32) * np.float32(0.001)):
            sys.exit(f"seed {seed} request {i}: answer does not match its request")
        r.release()
print(f"ok {n}")
