"""diffusers on models/embedded, with no overrides: the reference the Rust parity test reads.

Loads the embedded model folder exactly as a diffusers user would (UNet2DConditionModel,
AutoencoderKL and DDIMScheduler via from_pretrained, nothing forced), runs one DidSee
request on a fixed 96x64 frame, with the folder's context border and depth-image layout
(`depth_input`: the left half of the box counts as holes the fill made up; one DDIM step at the
scheduler's own first timestep, x0 from
`scheduler.step(...).pred_original_sample`) and writes
tests/fixtures/reference/embedded_pipeline.safetensors (the frame and the predicted depth).
If the folder's scheduler_config.json left a key to diffusers' default that changes the
result (clip_sample, set_alpha_to_one, ...), the Rust test fails.

    target/ref-venv/bin/python tools/make_embedded_fixture.py

Same pinned versions and venv as make_reference_fixtures.py (tools/README.md).
"""

import json
import os
import sys

import torch
from safetensors.torch import load_file, save_file

from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_reference_fixtures import (  # noqa: E402
    DEPTH_TASK,
    REPO,
    SEM_TASK,
    install_cross_task_attention,
)

MODEL = os.path.join(REPO, "models", "embedded")
OUT = os.path.join(REPO, "tests", "fixtures", "reference", "embedded_pipeline.safetensors")
W, H = 96, 64  # a multiple of the folder's pad_multiple_px (32)


def frame():
    """A table-top-like frame: a gradient floor, a bright box, depth in [0.4, 1.4] m."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32),
                          torch.arange(W, dtype=torch.float32), indexing="ij")
    r = 60 + 120 * u / W
    g = 80 + 100 * v / H
    b = 140 - 60 * u / W
    box = (u > 30) & (u < 62) & (v > 18) & (v < 46)
    r, g, b = (torch.where(box, torch.full_like(c, val), c) for c, val in
               ((r, 220.0), (g, 200.0), (b, 40.0)))
    rgb = torch.stack([r, g, b], dim=-1).round().to(torch.uint8)
    depth = 0.4 + 1.0 * (H - 1 - v) / (H - 1)
    depth = torch.where(box, torch.full_like(depth, 0.75), depth)
    measured = ~(box & (u < 46))
    return rgb, depth, measured


def main():
    torch.set_num_threads(1)
    cfg = json.load(open(os.path.join(MODEL, "didsee.json")))
    assert cfg["target_input"] == "zeros"
    # The context border of didsee.json, edge pixels replicated, then up to the size multiple:
    # what the Rust pipeline's pad_frames does.
    c = cfg.get("context_pad_px") or 0
    m = cfg.get("pad_multiple_px") or 8
    ph, pw = -(-(H + 2 * c) // m) * m, -(-(W + 2 * c) // m) * m
    pad = (c, pw - W - c, c, ph - H - c)
    unet = UNet2DConditionModel.from_pretrained(os.path.join(MODEL, "unet")).eval()
    vae = AutoencoderKL.from_pretrained(os.path.join(MODEL, "vae")).eval()
    sched = DDIMScheduler.from_pretrained(os.path.join(MODEL, "scheduler"))
    install_cross_task_attention(unet)
    emb = load_file(os.path.join(MODEL, cfg["empty_prompt_embedding"]))["empty_prompt_embedding"]
    sf = vae.config.scaling_factor
    dmin, dmax = cfg["default_range_m"]

    rgb, depth, measured = frame()
    x = rgb.float().div(255.0).mul(2.0).sub(1.0).permute(2, 0, 1).unsqueeze(0)
    dn = (2.0 * (depth.clamp(dmin, dmax) - dmin) / (dmax - dmin) - 1.0)
    dn = dn.reshape(1, 1, H, W).repeat(1, 3, 1, 1)
    layout = cfg.get("depth_input", "replicated")
    if layout == "validity_channel":
        dn[0, 2] = torch.where(measured, 1.0, -1.0)
    else:
        assert layout == "replicated", layout
    sched.set_timesteps(1)
    t = sched.timesteps[0]
    with torch.no_grad():
        xp = torch.nn.functional.pad(x, pad, mode="replicate")
        dp = torch.nn.functional.pad(dn, pad, mode="replicate")
        z_rgb = vae.encode(xp).latent_dist.mean * sf
        z_d = vae.encode(dp).latent_dist.mean * sf
        z_t = torch.zeros_like(z_rgb)
        inp = torch.cat([torch.cat([z_rgb, z_d, z_t], dim=1)] * 2, dim=0)
        cls = torch.tensor([DEPTH_TASK, SEM_TASK], dtype=torch.float32)
        v = unet(inp, torch.stack([t, t]), encoder_hidden_states=emb.repeat(2, 1, 1),
                 class_labels=cls).sample
        x0 = sched.step(v, t, torch.cat([z_t, z_t])).pred_original_sample
        dec = vae.decode(x0 / sf).sample[:, :, c:c + H, c:c + W]
    pred = (dec[0].mean(dim=0).clamp(-1.0, 1.0) + 1.0) / 2.0 * (dmax - dmin) + dmin
    print(f"timestep {int(t)}, x0 = -v: {torch.allclose(x0, -v, atol=1e-6)}, "
          f"pred depth {pred.min():.4f}..{pred.max():.4f} m")
    save_file({
        "rgb": rgb.float().contiguous(),
        "depth_m": depth.contiguous(),
        "measured": measured.float().contiguous(),
        "range_m": torch.tensor([dmin, dmax]),
        "pred_depth_m": pred.contiguous(),
    }, OUT)
    print(f"wrote {os.path.relpath(OUT, REPO)}")


if __name__ == "__main__":
    main()
