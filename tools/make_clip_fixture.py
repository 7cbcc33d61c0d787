"""Tiny random CLIP text encoder (transformers CLIPTextModel) and its output, for the Rust
parity test of the empty-prompt embedding that `didsee init-from-sd2` computes.

    target/ref-venv/bin/python tools/make_clip_fixture.py

Writes tests/fixtures/tiny-sd2-text-encoder/text_encoder/{config.json, model.safetensors} and
tests/fixtures/reference/clip_text.safetensors (`input_ids` [1, 8] as float32, `last_hidden_state`
[1, 8, 16]). Token ids: BOS 14, EOS 15, pad 0 (the SD2 tokenizer uses 49406, 49407, 0).
"""

from pathlib import Path

import torch
from safetensors.torch import save_file
from transformers import CLIPTextConfig, CLIPTextModel

ROOT = Path(__file__).resolve().parents[1] / "tests" / "fixtures"
torch.manual_seed(7)
torch.set_num_threads(1)
config = CLIPTextConfig(
    vocab_size=16,
    hidden_size=16,
    intermediate_size=32,
    num_hidden_layers=2,
    num_attention_heads=2,
    max_position_embeddings=8,
    hidden_act="gelu",
    layer_norm_eps=1e-5,
    projection_dim=8,
)
model = CLIPTextModel(config).eval()
with torch.no_grad():
    for p in model.parameters():
        p.copy_(torch.randn_like(p) * 0.3)
out_dir = ROOT / "tiny-sd2-text-encoder" / "text_encoder"
model.save_pretrained(out_dir, safe_serialization=True)
ids = torch.tensor([[14, 15, 0, 0, 0, 0, 0, 0]])
with torch.no_grad():
    hidden = model(input_ids=ids).last_hidden_state
# transformers' CLIP attends causally; check the two-token run equals the first two rows.
with torch.no_grad():
    two = model(input_ids=ids[:, :2]).last_hidden_state
assert torch.allclose(two, hidden[:, :2], atol=1e-6), (two - hidden[:, :2]).abs().max()
save_file(
    {"input_ids": ids.float(), "last_hidden_state": hidden.contiguous()},
    str(ROOT / "reference" / "clip_text.safetensors"),
)
print("clip fixture:", list(out_dir.iterdir()), hidden.shape, float(hidden.abs().mean()))
