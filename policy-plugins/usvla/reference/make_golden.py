#!/usr/bin/env python3
"""Golden files for the pi0.5 parity test of `usvla-net` (tests/parity.rs).

Runs the PyPI `lerobot` package's pi0.5 (`PI05Pytorch.sample_actions`, float32, CPU) at tiny
dimensions with seeded random weights, and writes into `tests/golden/`:

  config.json          our NetConfig for those dimensions (USFM / fusion sizes are ours; the
                       reference has no ultrasound branch, so parity covers the pi0.5 backbone)
  model.safetensors    the reference weights under their own names (the layout usvla-net loads)
  inputs.safetensors   image_0_u8 [3,224,224] (u8; the network sees x / 255 * 2 - 1),
                       image 1 is missing (all -1, mask false), image_valid [2] (u8),
                       tokens [L] (i64), token_valid [L] (u8), noise [50, 32],
                       expected_actions [50, 32], expected_velocity_t1 [50, 32]

lerobot hard-codes its Gemma / SigLIP sizes, so the configs are rewritten before construction
(`get_gemma_config` and the two model constructors are wrapped); nothing calls
`from_pretrained`, and token ids are fed directly. lerobot's joint attention reshapes to
8 heads, so the tiny configs keep 8 heads.

Usage (Python 3.12):  python3.12 -m venv .venv && .venv/bin/pip install "lerobot[pi]==0.6.1"
                      .venv/bin/python policy-plugins/usvla/reference/make_golden.py
"""

import json
import pathlib

import torch
from safetensors.torch import save_file

import lerobot
import lerobot_dims
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "golden"
SEED = 20261213
VOCAB = 64
TOKENS = 24
PREFIX = dict(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=8)
EXPERT = dict(width=16, depth=2, mlp_dim=32, num_heads=8, num_kv_heads=1, head_dim=8)
VISION = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=2, num_attention_heads=2)

lerobot_dims.resize(PREFIX, EXPERT, VISION, VOCAB)


def main():
    torch.manual_seed(SEED)
    config = PI05Config(dtype="float32")
    model = modeling_pi05.PI05Pytorch(config).eval()
    params = {}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lm_head" in name:
                continue
            gain = name.endswith("weight") and ("layer_norm" in name or "post_layernorm" in name)
            p.copy_(torch.randn_like(p) * 0.1 + (1.0 if gain else 0.0))
            params[name] = p.detach().clone().contiguous()
    n_vision = (224 // 14) ** 2
    pixels = torch.randint(0, 256, (3, 224, 224), dtype=torch.uint8)
    images = [(pixels.float() / 255.0 * 2 - 1)[None], torch.full((1, 3, 224, 224), -1.0)]
    image_valid = [True, False]
    tokens = torch.randint(0, VOCAB, (1, TOKENS))
    token_valid = torch.zeros(1, TOKENS, dtype=torch.bool)
    token_valid[0, :17] = True
    noise = torch.randn(1, config.chunk_size, config.max_action_dim)
    img_masks = [torch.tensor([v]) for v in image_valid]
    with torch.no_grad():
        actions = model.sample_actions(images, img_masks, tokens, token_valid, noise=noise.clone())
        # Velocity at t = 1 (the first Euler step) for diagnosis.
        one_step = model.sample_actions(
            images, img_masks, tokens, token_valid, noise=noise.clone(), num_steps=1
        )
        velocity = noise - one_step
    OUT.mkdir(parents=True, exist_ok=True)
    save_file(params, str(OUT / "model.safetensors"))
    save_file(
        {
            "image_0_u8": pixels.contiguous(),
            "image_valid": torch.tensor(image_valid, dtype=torch.uint8),
            "tokens": tokens[0].to(torch.int64).contiguous(),
            "token_valid": token_valid[0].to(torch.uint8).contiguous(),
            "noise": noise[0].contiguous(),
            "expected_actions": actions[0].to(torch.float32).contiguous(),
            "expected_velocity_t1": velocity[0].to(torch.float32).contiguous(),
        },
        str(OUT / "inputs.safetensors"),
    )
    net_config = {
        "name": f"golden-lerobot-{lerobot.__version__}",
        "vision": {
            "image_size": 224,
            "patch_size": 14,
            "width": VISION["hidden_size"],
            "depth": VISION["num_hidden_layers"],
            "heads": VISION["num_attention_heads"],
            "mlp_dim": VISION["intermediate_size"],
        },
        "prefix": {
            "width": PREFIX["width"],
            "depth": PREFIX["depth"],
            "heads": PREFIX["num_heads"],
            "kv_heads": PREFIX["num_kv_heads"],
            "head_dim": PREFIX["head_dim"],
            "mlp_dim": PREFIX["mlp_dim"],
        },
        "expert": {
            "width": EXPERT["width"],
            "depth": EXPERT["depth"],
            "heads": EXPERT["num_heads"],
            "kv_heads": EXPERT["num_kv_heads"],
            "head_dim": EXPERT["head_dim"],
            "mlp_dim": EXPERT["mlp_dim"],
        },
        "usfm": {
            "variant": "beit",
            "image_size": 224,
            "patch_size": 16,
            "width": 16,
            "depth": 1,
            "heads": 2,
            "mlp_dim": 32,
            "token_grid": 16,
        },
        "fusion": {"heads": 2, "ffn_dim": 32},
        "vocab_size": VOCAB,
        "max_token_len": TOKENS,
        "num_cameras": 2,
        "chunk_length": config.chunk_size,
        "max_action_dim": config.max_action_dim,
        "action_dim": 6,
        "state_dim": 6,
        "num_steps": config.num_inference_steps,
    }
    (OUT / "config.json").write_text(json.dumps(net_config, indent=2) + "\n")
    print(
        f"lerobot {lerobot.__version__}, torch {torch.__version__}: {len(params)} tensors, "
        f"{sum(p.numel() for p in params.values())} parameters, {n_vision} tokens per image, "
        f"actions |max| {actions.abs().max().item():.4f} -> {OUT}"
    )


if __name__ == "__main__":
    main()
