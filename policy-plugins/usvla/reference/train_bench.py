#!/usr/bin/env python3
"""Training throughput of the PyPI `lerobot` pi0.5 (`PI05Pytorch.forward`, float32, CPU) at the
dimensions of `benches/train_throughput.rs`: the peer of `usvla train` for the ratio that bench
prints.

One step: a batch of `--batch` samples (two 64 px camera images, a 32-token prompt, a 50 x 32
action chunk), the flow-matching loss as lerobot computes it (time from its Beta(1.5, 1), its
noise), backward, AdamW (0.9, 0.95, 1e-8). Prints one JSON line:
{"samples_per_s": ..., "steps": ..., "batch": ..., "threads": ..., "parameters": ...}.

lerobot's joint attention reshapes to 8 heads, so both sides use 8 query heads of 16.
Usage: python train_bench.py --batch 16 --steps 10 --threads 2
"""

import argparse
import json
import time

import torch

import lerobot_dims
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config

VOCAB = 314  # usvla-net tokenize::TINY_VOCAB_SIZE
TOKENS = 32
IMAGE = 64
PATCH = 16
GEMMA = dict(width=128, depth=4, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=16)
VISION = dict(hidden_size=128, intermediate_size=512, num_hidden_layers=4, num_attention_heads=4)

lerobot_dims.resize(GEMMA, GEMMA, VISION, VOCAB, image_size=IMAGE, patch_size=PATCH)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = PI05Config(dtype="float32")
    model = modeling_pi05.PI05Pytorch(config).train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), eps=1e-8)
    b = args.batch
    images = [torch.rand(b, 3, IMAGE, IMAGE) * 2 - 1 for _ in range(2)]
    masks = [torch.ones(b, dtype=torch.bool) for _ in range(2)]
    tokens = torch.randint(0, VOCAB, (b, TOKENS))
    token_masks = torch.ones(b, TOKENS, dtype=torch.bool)
    actions = torch.rand(b, config.chunk_size, config.max_action_dim) * 2 - 1

    def step():
        noise = model.sample_noise(actions.shape, actions.device)
        t = model.sample_time(b, actions.device)
        loss = model.forward(images, masks, tokens, token_masks, actions, noise, t).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    step()  # warm-up
    start = time.perf_counter()
    for _ in range(args.steps):
        step()
    elapsed = time.perf_counter() - start
    print(
        json.dumps(
            {
                "samples_per_s": args.steps * b / elapsed,
                "steps": args.steps,
                "batch": b,
                "threads": args.threads,
                "parameters": sum(p.numel() for p in params),
            }
        )
    )


if __name__ == "__main__":
    main()
