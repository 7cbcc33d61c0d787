#!/usr/bin/env python3
# Reference-fixture generator for didsee's Rust parity tests (developer-side only; CI never runs it).
#
# Pinned versions used to produce the committed fixtures (CPU, float32, 1 thread):
#   python      3.11.7
#   torch       2.15.0 (PyPI default wheel, 2.15.0+cu132; run on CPU)
#   diffusers   0.43.0
#   safetensors 0.8.0
#   numpy       2.4.6
#   (install into a venv of its own, see tools/README.md:
#    pip install torch==2.15.0 diffusers==0.43.0 safetensors==0.8.0 numpy==2.4.6)
#
# Regenerate (from the repository root):
#   target/ref-venv/bin/python tools/make_reference_fixtures.py
#
# Everything is built from fixed seeds: tiny random-weight models in diffusers layout, plus
# reference inputs/outputs computed with torch + diffusers. See tools/README.md. The pipeline
# is DidSee's (arXiv 2506.21034) single-step inference as model/ implements it; note x0 = -v.
"""Make tiny DidSee / SD2 reference fixtures under tests/fixtures/."""

import argparse
import hashlib
import json
import math
import os
import shutil
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

import diffusers
from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
from diffusers.models.attention_processor import Attention, AttnProcessor2_0
from diffusers.models.embeddings import Timesteps

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(REPO, "tests", "fixtures")

SCALING_FACTOR = 0.18215  # SD2 VAE scaling factor (diffusers default, not written in config)
DEPTH_TASK = [math.sin(1.0), math.sin(0.0), math.cos(1.0), math.cos(0.0)]
SEM_TASK = [math.sin(0.0), math.sin(1.0), math.cos(0.0), math.cos(1.0)]

DIDSEE_JSON = {
    "task_switcher": True,
    "cross_task_attention": True,
    "target_input": "zeros",
    "empty_prompt_embedding": "empty_prompt_embedding.safetensors",
    "default_range_m": [0.3, 1.5],
    "palette": [[0, 0, 0], [255, 0, 255], [0, 255, 0], [127, 255, 127]],
}

UNET_COMMON = dict(
    sample_size=8,
    out_channels=4,
    down_block_types=["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
    up_block_types=["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    block_out_channels=[16, 16, 32],
    layers_per_block=2,
    attention_head_dim=[2, 2, 4],  # SD2 convention: the NUMBER of heads (head dim 8 here)
    cross_attention_dim=16,
    norm_num_groups=8,
    use_linear_projection=True,
    flip_sin_to_cos=True,
    freq_shift=0,
)

VAE_CONFIG = dict(
    in_channels=3,
    out_channels=3,
    down_block_types=["DownEncoderBlock2D", "DownEncoderBlock2D"],
    up_block_types=["UpDecoderBlock2D", "UpDecoderBlock2D"],
    block_out_channels=[16, 32],
    layers_per_block=1,
    latent_channels=4,
    norm_num_groups=8,
)
VAE_FACTOR = 2 ** (len(VAE_CONFIG["block_out_channels"]) - 1)

SCHED_CONFIG = dict(
    num_train_timesteps=1000,
    beta_start=0.00085,
    beta_end=0.012,
    beta_schedule="scaled_linear",
    prediction_type="v_prediction",
    rescale_betas_zero_snr=True,
    timestep_spacing="trailing",
    clip_sample=False,
    set_alpha_to_one=False,
    steps_offset=1,
)


# --------------------------------------------------------------------------------------------
# Cross-task self-attention (GeoWizard style) in every attn1, reusing its projections.
# --------------------------------------------------------------------------------------------
class CrossTaskAttnProcessor:
    """Joint depth/semantic self-attention for attn1.

    The batch is [depth half; semantic half]; sample i of each half is paired. Queries come from
    the sample's own tokens; keys and values from cat([tokens_depth_i, tokens_sem_i], dim=seq) for
    both halves. Reuses attn's to_q/to_k/to_v/to_out, no new parameters.
    """

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None,
                 temb=None, *args, **kwargs):
        assert encoder_hidden_states is None, "cross-task attention is for attn1 (self) only"
        assert attention_mask is None
        assert attn.spatial_norm is None and attn.group_norm is None
        assert not attn.residual_connection
        assert hidden_states.ndim == 3
        b, n, _ = hidden_states.shape
        assert b % 2 == 0, "batch must be [depth; semantic]"
        half = b // 2

        q = attn.to_q(hidden_states)
        k = attn.to_k(hidden_states)
        v = attn.to_v(hidden_states)

        # Joint keys/values: for pair i, cat([depth_i, sem_i], seq); same for both halves.
        kj = torch.cat([k[:half], k[half:]], dim=1)
        vj = torch.cat([v[:half], v[half:]], dim=1)
        kj = torch.cat([kj, kj], dim=0)
        vj = torch.cat([vj, vj], dim=0)

        heads = attn.heads
        inner = k.shape[-1]
        hd = inner // heads
        q = q.view(b, n, heads, hd).transpose(1, 2)
        kj = kj.view(b, 2 * n, heads, hd).transpose(1, 2)
        vj = vj.view(b, 2 * n, heads, hd).transpose(1, 2)
        if attn.norm_q is not None:
            q = attn.norm_q(q)
        if attn.norm_k is not None:
            kj = attn.norm_k(kj)

        scores = torch.matmul(q, kj.transpose(-1, -2)) * attn.scale
        probs = scores.float().softmax(dim=-1).to(q.dtype)
        out = torch.matmul(probs, vj)  # [b, heads, n, hd]
        out = out.transpose(1, 2).reshape(b, n, heads * hd).to(q.dtype)
        out = attn.to_out[0](out)
        out = attn.to_out[1](out)
        out = out / attn.rescale_output_factor
        return out


def install_cross_task_attention(unet):
    procs = {}
    n = 0
    for name, proc in unet.attn_processors.items():
        if name.endswith("attn1.processor"):
            procs[name] = CrossTaskAttnProcessor()
            n += 1
        else:
            procs[name] = proc
    unet.set_attn_processor(procs)
    return n


def check_toy_attention():
    """Hand-computed toy numbers: identity projections, 1 head, C=2, N=2, batch [depth; semantic]."""
    attn = Attention(query_dim=2, heads=1, dim_head=2, bias=False, out_bias=True)
    with torch.no_grad():
        for lin in (attn.to_q, attn.to_k, attn.to_v, attn.to_out[0]):
            lin.weight.copy_(torch.eye(2))
        attn.to_out[0].bias.zero_()
    attn.eval()
    x = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.5, 0.5], [1.0, -1.0]]])
    want_joint = torch.tensor([[[0.73581, -0.04877], [0.44590, 0.45439]],
                               [[0.59483, 0.21550], [0.86992, -0.40870]]])
    want_plain = torch.tensor([[[0.66976, 0.33024], [0.33024, 0.66976]],
                               [[0.70626, -0.11878], [0.90221, -0.70664]]])
    with torch.no_grad():
        attn.set_processor(AttnProcessor2_0())
        plain = attn(x)
        attn.set_processor(CrossTaskAttnProcessor())
        joint = attn(x)
    err_j = (joint - want_joint).abs().max().item()
    err_p = (plain - want_plain).abs().max().item()
    print("toy cross-task attention:", [[[round(v, 5) for v in r] for r in s] for s in joint.tolist()])
    print("toy plain attention:     ", [[[round(v, 5) for v in r] for r in s] for s in plain.tolist()])
    print(f"toy attention max |err|: joint {err_j:.2e}, plain {err_p:.2e} (tolerance 1e-5)")
    assert err_j < 1e-5, f"cross-task toy attention mismatch: {joint}"
    assert err_p < 1e-5, f"plain toy attention mismatch: {plain}"


# --------------------------------------------------------------------------------------------
# Weight randomisation: every parameter overwritten, nothing left at zero or one.
# --------------------------------------------------------------------------------------------
def randomise_(module, seed, out_gain=None):
    """Overwrite every parameter (and floating buffer) from a fixed-seed generator.

    >=2-D weights: normal(0, 1/sqrt(fan_in)) (keeps activations O(1) through the residual stack);
    1-D weights (norm scales): 1 + normal(0, 0.2); biases: normal(0, 0.2).
    out_gain: optional {param name: extra multiplier}.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if p.ndim >= 2:
                fan_in = int(np.prod(p.shape[1:]))
                val = torch.randn(p.shape, generator=g) / math.sqrt(fan_in)
            elif name.endswith("bias"):
                val = 0.2 * torch.randn(p.shape, generator=g)
            else:
                val = 1.0 + 0.2 * torch.randn(p.shape, generator=g)
            if out_gain and name in out_gain:
                val = val * out_gain[name]
            # torch's CPU randn returns an exact 0.0 about once per ~4M draws: nudge those.
            val = torch.where(val == 0, torch.full_like(val, 1e-3), val)
            p.copy_(val)
        for name, b in module.named_buffers():
            if b.is_floating_point():
                raise RuntimeError(f"unexpected floating buffer {name}; randomise it explicitly")
    for name, p in module.named_parameters():
        assert (p != 0).all(), f"{name} still has zeros"


def round_to_half_(module):
    """Make every parameter exactly float16-representable (computation stays float32)."""
    with torch.no_grad():
        for _, p in module.named_parameters():
            p.copy_(p.half().float())
            assert (p != 0).all()


def make_unet(in_channels, didsee, seed, half):
    kw = dict(UNET_COMMON, in_channels=in_channels)
    if didsee:
        kw.update(class_embed_type="projection", projection_class_embeddings_input_dim=4)
    unet = UNet2DConditionModel(**kw)
    randomise_(unet, seed)
    if half:
        round_to_half_(unet)
    return unet.eval()


def make_vae(seed, half):
    vae = AutoencoderKL(**VAE_CONFIG)
    randomise_(vae, seed)
    if half:
        round_to_half_(vae)
    return vae.eval()


def save_model(model, path, half):
    """save_pretrained; with half, the weights file is float16 (values already exact in f16)."""
    if half:
        model.to(torch.float16)
    model.save_pretrained(path, safe_serialization=True)
    if half:
        model.to(torch.float32)


def load_model(cls, path):
    return cls.from_pretrained(path, torch_dtype=torch.float32, low_cpu_mem_usage=False).eval()


def randn(shape, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(shape, generator=g)


def stats(name, t):
    t = t.double()
    print(f"  {name:28s} {list(t.shape)} mean {t.mean():+.4f} std {t.std():.4f} "
          f"min {t.min():+.4f} max {t.max():+.4f}")


# --------------------------------------------------------------------------------------------
# Pipeline (single-step inference, as in tools/README.md), on the saved tiny-didsee folder.
# --------------------------------------------------------------------------------------------
def run_pipeline(folder, rgb_u8, depth_m, rng_m):
    cfg = json.load(open(os.path.join(folder, "didsee.json")))
    assert cfg["target_input"] == "zeros"
    unet = load_model(UNet2DConditionModel, os.path.join(folder, "unet"))
    vae = load_model(AutoencoderKL, os.path.join(folder, "vae"))
    n = install_cross_task_attention(unet)
    assert n > 0
    sf = vae.config.scaling_factor
    assert abs(sf - SCALING_FACTOR) < 1e-12
    factor = 2 ** (len(vae.config.block_out_channels) - 1)
    emb = load_file(os.path.join(folder, cfg["empty_prompt_embedding"]))["empty_prompt_embedding"]
    dmin, dmax = rng_m

    h, w, _ = rgb_u8.shape
    x = rgb_u8.float().div(255.0).mul(2.0).sub(1.0).permute(2, 0, 1).unsqueeze(0)  # [1,3,H,W]
    d = depth_m.clamp(dmin, dmax)  # no holes in the fixture: filling is the identity
    dn = 2.0 * (d - dmin) / (dmax - dmin) - 1.0
    dn = dn.reshape(1, 1, h, w).repeat(1, 3, 1, 1)
    ph = (factor - h % factor) % factor
    pw = (factor - w % factor) % factor
    x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    dn = F.pad(dn, (0, pw, 0, ph), mode="replicate")

    with torch.no_grad():
        z_rgb = vae.encode(x).latent_dist.mean * sf
        z_d = vae.encode(dn).latent_dist.mean * sf
        z_y = torch.zeros_like(z_rgb)
        inp = torch.cat([z_rgb, z_d, z_y], dim=1)  # [1,12,h,w]
        inp = torch.cat([inp, inp], dim=0)  # [depth; semantic]
        t = torch.tensor([999.0, 999.0])
        cls = torch.tensor([DEPTH_TASK, SEM_TASK], dtype=torch.float32)
        ehs = emb.repeat(2, 1, 1)
        v = unet(inp, t, encoder_hidden_states=ehs, class_labels=cls).sample
        x0 = -v
        dec = vae.decode(x0 / sf).sample  # [2,3,H',W']
    depth_n = dec[0].mean(dim=0).clamp(-1.0, 1.0)
    pred = (depth_n + 1.0) / 2.0 * (dmax - dmin) + dmin
    return {
        "pred_depth_m": pred[:h, :w].contiguous(),
        "semantic_decoded": dec[1, :, :h, :w].contiguous(),
        "unet_output": v.contiguous(),
        "unet_input": inp.contiguous(),
        "latent_rgb": z_rgb.contiguous(),
        "latent_depth": z_d.contiguous(),
    }


# --------------------------------------------------------------------------------------------
def alphas_cumprod_f64(rescale):
    betas = np.linspace(0.00085 ** 0.5, 0.012 ** 0.5, 1000, dtype=np.float64) ** 2
    ab = np.cumprod(1.0 - betas)
    if rescale:
        s = np.sqrt(ab)
        s0, sT = s[0], s[-1]
        s = (s - sT) * s0 / (s0 - sT)
        ab = s ** 2
    return ab


def make_scheduler_json(path):
    out = {
        "_note": "alphas_cumprod_original/_rescaled are diffusers' DDIMScheduler.alphas_cumprod "
                 "(computed by diffusers in float32, written as doubles). *_float64 are the same "
                 "formulas evaluated in float64 with numpy. timesteps: set_timesteps(N) with the "
                 "config below, only timestep_spacing changed.",
        "config": SCHED_CONFIG,
    }
    for key, rescale in (("original", False), ("rescaled", True)):
        s = DDIMScheduler(**dict(SCHED_CONFIG, rescale_betas_zero_snr=rescale))
        ac = s.alphas_cumprod.double().numpy()
        out[f"alphas_cumprod_{key}"] = [float(v) for v in ac]
        ref = alphas_cumprod_f64(rescale)
        out[f"alphas_cumprod_{key}_float64"] = [float(v) for v in ref]
        assert np.abs(ac - ref).max() < 5e-7, (key, np.abs(ac - ref).max())
    # Reference alpha_bar values of the SD2 schedule, original and zero-terminal-SNR (float64).
    table = {0: (0.99915000, 0.99915000), 1: (0.99829603, 0.99823345),
             499: (0.27766965, 0.24235917), 500: (0.27633268, 0.24101878),
             998: (4.7166989e-3, 1.9678881e-7), 999: (4.6600985e-3, 0.0)}
    for t, (o, r) in table.items():
        assert math.isclose(out["alphas_cumprod_original_float64"][t], o, rel_tol=1e-7, abs_tol=1e-12), t
        assert math.isclose(out["alphas_cumprod_rescaled_float64"][t], r, rel_tol=1e-7, abs_tol=1e-12), t
    assert out["alphas_cumprod_rescaled"][999] == 0.0
    assert abs(sum(out["alphas_cumprod_original_float64"]) - 373.37663) < 1e-4
    assert abs(sum(out["alphas_cumprod_rescaled_float64"]) - 352.17934) < 1e-4

    ts = {}
    for spacing, ns in (("trailing", [1, 2, 4, 10]), ("leading", [1, 2, 5]), ("linspace", [1])):
        ts[spacing] = {}
        for n in ns:
            s = DDIMScheduler(**dict(SCHED_CONFIG, timestep_spacing=spacing))
            s.set_timesteps(n)
            ts[spacing][str(n)] = [int(v) for v in s.timesteps.tolist()]
    out["timesteps"] = ts
    assert ts["trailing"]["1"] == [999] and ts["trailing"]["2"] == [999, 499]
    assert ts["trailing"]["4"] == [999, 749, 499, 249]
    assert ts["leading"]["1"] == [1] and ts["leading"]["2"] == [501, 1]
    assert ts["leading"]["5"] == [801, 601, 401, 201, 1]
    assert ts["linspace"]["1"] == [0]
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


def check_timestep_embedding(path):
    """Raw sinusoidal embedding at t=999.

    `embedding` is diffusers' float32 output. At t=999 the arguments reach ~1000 rad, where one
    float32 ulp of the frequency moves cos by up to ~6e-5, so implementations agree only to ~1e-4
    (torch's float32 exp differs by an ulp from numpy's at some indices). `embedding_float64` is
    the same formula in float64 throughout, for reference. The expected values checked below
    come from float32 frequencies with a float64 cos, i.e. neither of these exactly.
    """
    tp = Timesteps(320, flip_sin_to_cos=True, downscale_freq_shift=0)
    e = tp(torch.tensor([999.0]))
    assert list(e.shape) == [1, 320]
    freqs = np.exp(-math.log(10000.0) * np.arange(160, dtype=np.float64) / 160.0)
    arg = 999.0 * freqs
    e64 = np.concatenate([np.cos(arg), np.sin(arg)])[None, :]
    want_cos = [0.99964988, 0.80267751, -0.27812076, 0.17680281]
    want_sin = [-0.02646075, 0.59641325]
    got_cos = e[0, :4].tolist()
    got_sin = e[0, 160:162].tolist()
    print("timestep embedding t=999 (diffusers f32): cos", [round(v, 8) for v in got_cos],
          "sin", [round(v, 8) for v in got_sin])
    print("timestep embedding t=999 (float64):       cos", [round(float(v), 8) for v in e64[0, :4]],
          "sin", [round(float(v), 8) for v in e64[0, 160:162]])
    print(f"  max |diffusers f32 - float64| over 320 values: {np.abs(e.double().numpy() - e64).max():.2e}")
    assert np.allclose(got_cos, want_cos, atol=1e-4) and np.allclose(got_sin, want_sin, atol=1e-4)
    assert np.abs(e.double().numpy() - e64).max() < 2e-4
    save_file({"timestep": torch.tensor([999.0]), "embedding": e.contiguous(),
               "embedding_float64": torch.from_numpy(e64).contiguous()}, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=FIXTURES, help="fixtures root (default: tests/fixtures)")
    ap.add_argument("--half-weights", action="store_true",
                    help="store model weights as float16 (values rounded to f16 before any "
                         "reference is computed, so parity stays exact); halves the weight files")
    args = ap.parse_args()

    torch.manual_seed(0)
    torch.set_num_threads(1)  # reproducible reductions regardless of the machine's core count
    torch.use_deterministic_algorithms(True)
    print(f"torch {torch.__version__}, diffusers {diffusers.__version__}, numpy {np.__version__}")
    import safetensors
    pinned = {"torch": "2.15.0", "diffusers": "0.43.0", "safetensors": "0.8.0", "numpy": "2.4.6"}
    have = {"torch": torch.__version__.split("+")[0], "diffusers": diffusers.__version__,
            "safetensors": safetensors.__version__, "numpy": np.__version__}
    for k, v in pinned.items():
        if have[k] != v:
            print(f"WARNING: {k} {have[k]} differs from the pinned {v}; outputs may differ in the last bits")

    check_toy_attention()

    root = args.out
    didsee_dir = os.path.join(root, "tiny-didsee")
    plain_dir = os.path.join(root, "tiny-sd2-unet")
    ref_dir = os.path.join(root, "reference")
    for d in (didsee_dir, plain_dir, ref_dir):
        if os.path.isdir(d):
            shutil.rmtree(d)
        os.makedirs(d)

    # ---- tiny-didsee model folder ----
    half = args.half_weights
    unet = make_unet(12, didsee=True, seed=1001, half=half)
    n_attn1 = install_cross_task_attention(unet)
    print(f"cross-task processor set on {n_attn1} attn1 modules")
    assert n_attn1 == 11  # 2 down x 2 + mid 1 + 2 up x 3
    vae = make_vae(seed=2002, half=half)
    save_model(unet, os.path.join(didsee_dir, "unet"), half)
    save_model(vae, os.path.join(didsee_dir, "vae"), half)
    sched = DDIMScheduler(**SCHED_CONFIG)
    sched.save_pretrained(os.path.join(didsee_dir, "scheduler"))
    emb = randn([1, 2, 16], seed=3003)
    save_file({"empty_prompt_embedding": emb}, os.path.join(didsee_dir, "empty_prompt_embedding.safetensors"))
    with open(os.path.join(didsee_dir, "didsee.json"), "w") as f:
        json.dump(DIDSEE_JSON, f, indent=2)
        f.write("\n")
    model_index = {
        "_class_name": "DidSeePipeline",
        "_diffusers_version": diffusers.__version__,
        "scheduler": ["diffusers", "DDIMScheduler"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
    }
    with open(os.path.join(didsee_dir, "model_index.json"), "w") as f:
        json.dump(model_index, f, indent=2)
        f.write("\n")

    # ---- tiny plain SD2 UNet ----
    plain = make_unet(4, didsee=False, seed=4004, half=half)
    save_model(plain, os.path.join(plain_dir, "unet"), half)

    print("reference stats:")
    with torch.no_grad():
        # ---- unet_didsee ----
        sample = randn([4, 12, 5, 7], seed=5005)
        t = torch.tensor([999.0, 500.0, 999.0, 10.0])
        cls = torch.tensor([DEPTH_TASK, DEPTH_TASK, SEM_TASK, SEM_TASK], dtype=torch.float32)
        ehs = randn([4, 2, 16], seed=5006)
        out = unet(sample, t, encoder_hidden_states=ehs, class_labels=cls).sample
        assert list(out.shape) == [4, 4, 5, 7]
        stats("unet_didsee.output", out)
        # Sanity: cross-task attention and task switcher both change the result.
        out_plain_attn = unet_with_default_attn(unet, sample, t, ehs, cls)
        d_attn = (out - out_plain_attn).abs().max().item()
        cls_sw = torch.tensor([SEM_TASK, SEM_TASK, DEPTH_TASK, DEPTH_TASK], dtype=torch.float32)
        d_cls = (out - unet(sample, t, encoder_hidden_states=ehs, class_labels=cls_sw).sample).abs().max().item()
        print(f"  max |diff| vs per-sample attention {d_attn:.3f}; vs swapped task labels {d_cls:.3f}")
        assert d_attn > 1e-2 and d_cls > 1e-2
        # Pairing: only (depth_i, sem_i) interact, so the pair (0, 2) alone gives the same rows.
        idx = [0, 2]
        out_pair = unet(sample[idx], t[idx], encoder_hidden_states=ehs[idx], class_labels=cls[idx]).sample
        d_pair = (out_pair - out[idx]).abs().max().item()
        print(f"  pair (0,2) run alone vs rows of the batch-4 run: max |diff| {d_pair:.1e}")
        assert d_pair < 1e-5
        save_file({"sample": sample, "timestep": t, "class_labels": cls,
                   "encoder_hidden_states": ehs, "output": out.contiguous()},
                  os.path.join(ref_dir, "unet_didsee.safetensors"))
        # The saved folder must reproduce the in-memory model exactly.
        unet_disk = load_model(UNet2DConditionModel, os.path.join(didsee_dir, "unet"))
        install_cross_task_attention(unet_disk)
        out_disk = unet_disk(sample, t, encoder_hidden_states=ehs, class_labels=cls).sample
        assert torch.equal(out, out_disk), (out - out_disk).abs().max()

        # ---- unet_plain ----
        sample = randn([2, 4, 6, 8], seed=6006)
        t = torch.tensor([999.0, 1.0])
        ehs = randn([2, 3, 16], seed=6007)
        out = plain(sample, t, encoder_hidden_states=ehs).sample
        stats("unet_plain.output", out)
        plain_disk = load_model(UNet2DConditionModel, os.path.join(plain_dir, "unet"))
        assert torch.equal(out, plain_disk(sample, t, encoder_hidden_states=ehs).sample)
        save_file({"sample": sample, "timestep": t, "encoder_hidden_states": ehs,
                   "output": out.contiguous()}, os.path.join(ref_dir, "unet_plain.safetensors"))

        # ---- vae ----
        g = torch.Generator().manual_seed(7007)
        image = torch.rand([2, 3, 12, 10], generator=g) * 2.0 - 1.0
        post = vae.encode(image).latent_dist
        moments = vae.quant_conv(vae.encoder(image))
        latent_mean = moments[:, :4]
        assert torch.equal(latent_mean, post.mean)
        latent = randn([2, 4, 6, 5], seed=7008)
        decoded = vae.decode(latent).sample
        vae_disk = load_model(AutoencoderKL, os.path.join(didsee_dir, "vae"))
        assert torch.equal(decoded, vae_disk.decode(latent).sample)
        assert torch.equal(latent_mean, vae_disk.encode(image).latent_dist.mean)
        stats("vae.latent_mean", latent_mean)
        stats("vae.decoded", decoded)
        save_file({"image": image, "latent_mean": latent_mean.contiguous(), "latent": latent,
                   "decoded": decoded.contiguous()}, os.path.join(ref_dir, "vae.safetensors"))

    # ---- scheduler ----
    make_scheduler_json(os.path.join(ref_dir, "scheduler.json"))

    # ---- timestep embedding ----
    check_timestep_embedding(os.path.join(ref_dir, "timestep_embedding_999.safetensors"))

    # ---- pipeline (loads the saved folder back from disk) ----
    g = torch.Generator().manual_seed(8008)
    H, W = 23, 19
    rgb = torch.randint(0, 256, (H, W, 3), generator=g, dtype=torch.uint8)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
    depth = 0.4 + 0.8 * (0.6 * yy + 0.4 * xx) + 0.05 * torch.rand((H, W), generator=g)
    depth = depth.float()
    assert depth.min() >= 0.3 and depth.max() <= 1.5
    res = run_pipeline(didsee_dir, rgb, depth, DIDSEE_JSON["default_range_m"])
    for k in ("pred_depth_m", "semantic_decoded", "unet_output"):
        stats("pipeline." + k, res[k])
    sat = ((res["pred_depth_m"] <= 0.3 + 1e-6) | (res["pred_depth_m"] >= 1.5 - 1e-6)).float().mean().item()
    print(f"  pipeline: fraction of depth pixels clipped at the range ends: {sat:.3f}")
    assert sat < 0.5, "depth mostly saturated: fixture would be blind"
    save_file({"rgb": rgb, "depth_m": depth, "range_m": torch.tensor(DIDSEE_JSON["default_range_m"]),
               **res}, os.path.join(ref_dir, "pipeline.safetensors"))

    list_fixtures(root)


def unet_with_default_attn(unet, sample, t, ehs, cls):
    saved = unet.attn_processors
    unet.set_attn_processor(AttnProcessor2_0())
    try:
        return unet(sample, t, encoder_hidden_states=ehs, class_labels=cls).sample
    finally:
        unet.set_attn_processor(saved)


def list_fixtures(root):
    print("\nfixtures:")
    total = 0
    for d in ("tiny-didsee", "tiny-sd2-unet", "reference"):
        for dirpath, _, files in sorted(os.walk(os.path.join(root, d))):
            for fn in sorted(files):
                p = os.path.join(dirpath, fn)
                size = os.path.getsize(p)
                total += size
                digest = hashlib.sha256(open(p, "rb").read()).hexdigest()[:16]
                print(f"  {os.path.relpath(p, root):60s} {size:9d} B  sha256 {digest}")
                if fn.endswith(".safetensors") and d != "tiny-didsee" and d != "tiny-sd2-unet" \
                        or fn == "empty_prompt_embedding.safetensors":
                    for k, v in load_file(p).items():
                        print(f"      {k:24s} {str(v.dtype).replace('torch.', ''):8s} {list(v.shape)}")
    print(f"  total {total} B")


if __name__ == "__main__":
    sys.exit(main())
