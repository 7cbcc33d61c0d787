"""Mean depth error in the outer 8-pixel band of the image against the interior, for the
fused default or the model's own output, through a running daemon.

    python tools/border_band.py SYNTH_DIR N fused|model SERVICE

SYNTH_DIR is a `didsee synth` folder (depth in 0.1 mm units); needs numpy and pillow beside
the Python client's requirements.
"""
import sys, json, numpy as np
from PIL import Image
sys.path.insert(0, "python")
from didsee_client import Client
root = sys.argv[1]; n = int(sys.argv[2]); model_only = sys.argv[3] == "model"
c = Client(sys.argv[4])
band, inner = [], []
for i in range(n):
    rgb = np.asarray(Image.open(f"{root}/{i:06d}_rgb.png").convert("RGB"))
    raw = np.asarray(Image.open(f"{root}/{i:06d}_depth_raw.png")).astype(np.uint16)
    gt = np.asarray(Image.open(f"{root}/{i:06d}_depth_gt.png")).astype(np.float32) * 1e-4
    done = c.complete(rgb, raw, depth_scale=1e-4, model_only=model_only, copy=True)
    err = np.abs(done.depth - gt); valid = gt > 0
    m = np.zeros_like(valid); m[:8] = m[-8:] = True; m[:, :8] = m[:, -8:] = True
    band.append(err[valid & m].mean()); inner.append(err[valid & ~m].mean())
print(f"{'model' if model_only else 'fused'}: band {np.mean(band)*1e3:.1f} mm, interior {np.mean(inner)*1e3:.1f} mm, ratio {np.mean(band)/np.mean(inner):.2f}")
