"""Round-trip latency of the Python client beside the Rust client, against one daemon.

    python python/bench_roundtrip.py [--backend fill] [--width 640 --height 480] [--requests 300]

Starts `didsee serve`, times the Python client's `complete()` (frame written into shared memory,
answer read in place), then runs `didsee-loadgen latency` (the Rust client) on the same daemon
with the same frame shape.
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))
import didsee_client as dc  # noqa: E402


def binary(name: str) -> str:
    for profile in ("release", "debug"):
        b = REPO / "target" / profile / name
        if b.exists():
            return str(b)
    sys.exit(f"{name} not built: cargo build --release --workspace")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="fill")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--requests", type=int, default=300)
    a = ap.parse_args()
    service = f"didsee/pybench-{os.getpid()}"
    daemon = subprocess.Popen(
        [binary("didsee"), "serve", "--backend", a.backend, "--service", service],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "DIDSEE_LOG": "warn"},
    )
    try:
        assert "ready" in daemon.stdout.readline()
        w, h = a.width, a.height
        rgb = (np.arange(h * w * 3) % 251).astype(np.uint8).reshape(h, w, 3)
        depth = (500 + np.arange(h * w) % 1000).astype(np.uint16).reshape(h, w)
        depth.reshape(-1)[::17] = 0
        lat = []
        with dc.Client(service, timeout=30) as c:
            for i in range(a.requests + 20):
                t0 = time.perf_counter()
                with c.complete(rgb, depth, depth_scale=0.001) as r:
                    r.depth.view(np.uint32).sum()
                if i >= 20:
                    lat.append((time.perf_counter() - t0) * 1e6)
        lat.sort()
        rust = subprocess.run(
            [binary("didsee-loadgen"), "latency", "--service", service, "--width", str(w),
             "--height", str(h), "--requests", str(a.requests)],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
        print(f"backend {a.backend}, {w}x{h}, {a.requests} round trips each")
        print("| client | p50 (us) | p99 (us) |")
        print("|---|---|---|")
        print(f"| python | {lat[len(lat) // 2]:.0f} | {lat[int(len(lat) * 0.99)]:.0f} |")
        print(rust)
    finally:
        daemon.terminate()
        daemon.wait()


if __name__ == "__main__":
    main()
