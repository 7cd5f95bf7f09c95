"""Time one training step: synthesis vs network, fp32 vs bf16 autocast (and channels-last).

    python -m training.bench_train_step [--model realtime] [--batch 16] [--steps 8] [--rounds 3]
                                        [--threads 2] [--variants fp32,bf16,fp32_cl,bf16_cl]

Variants are timed in interleaved rounds (each round runs every variant for ``--steps`` steps) on
the same synthesized batches, so a shared machine slows them alike; the table gives medians per
step and each variant's speed-up over fp32 measured in the same run. Synthesis (the sample
source) is timed separately on the same batches.
"""

from __future__ import annotations

import os

# Shared CPUs: OpenMP threads that busy-wait for a core another process holds make every op
# wait (10-50x slower steps). Only takes effect when this module is the first to load torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import copy
import sys
import time

import numpy as np
import torch

from training.configs import load_config
from training.models import ModelSpec, build_model, gflops, model_config
from training.train import autocast, landmark_loss, make_synth_source, resolve_layout
from noisetail_addon.core.body import load_body


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.bench_train_step", description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="realtime")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--variants", default="fp32,bf16,fp32_cl,bf16_cl")
    parser.add_argument("--corpus", default=None)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    cfg = load_config("realtime", {"model": args.model, "source.corpus": args.corpus})
    body = load_body()
    layout = resolve_layout(cfg.layout, body)
    spec = ModelSpec(model_config(args.model), layout.landmark_labels, layout.num_markers, layout.name)
    source = make_synth_source(cfg, body, layout, device, seed=0)
    synth_times, batches = [], []
    for _ in range(args.steps):
        start = time.perf_counter()
        batch = source.sample(args.batch)
        _ = batch.heatmaps  # the dense targets are part of a step's data cost
        if device.type == "cuda":
            torch.cuda.synchronize()
        synth_times.append(time.perf_counter() - start)
        batches.append(batch)

    base = build_model(spec).to(device)
    variants = args.variants.split(",")
    nets, opts = {}, {}
    for name in variants:
        net = copy.deepcopy(base)
        if name.endswith("_cl"):
            net = net.to(memory_format=torch.channels_last)
        nets[name], opts[name] = net, torch.optim.Adam(net.parameters(), lr=2e-4)
    times = {name: [] for name in variants}
    losses = {name: [] for name in variants}

    def step(name, batch):
        net, opt = nets[name], opts[name]
        depth = batch.depth.contiguous(memory_format=torch.channels_last) if name.endswith("_cl") else batch.depth
        with autocast(device, "bf16" if name.startswith("bf16") else "none"):
            out = net(depth)
        loss, _ = landmark_loss(out, batch, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    for name in variants:  # warm-up
        step(name, batches[0])
    for _ in range(args.rounds):
        for name in variants:
            for batch in batches:
                start = time.perf_counter()
                losses[name].append(step(name, batch))
                if device.type == "cuda":
                    torch.cuda.synchronize()
                times[name].append(time.perf_counter() - start)
    synth_ms = 1e3 * float(np.median(synth_times))
    fp32 = float(np.median(times[variants[0]]))
    print(f"model {args.model} ({gflops(spec.config, spec.num_landmarks):.3f} GFLOP fwd), batch {args.batch}, "
          f"{args.threads} threads, {device}; medians of {args.rounds} interleaved rounds x {args.steps} steps")
    print(f"synthesis (incl. dense heatmaps): {synth_ms:.1f} ms per batch")
    print(f"{'variant':10s} {'ms/step':>8s} {'speed-up':>9s} {'synth share':>12s} {'samples/s':>10s} {'last loss':>10s}")
    for name in variants:
        t = 1e3 * float(np.median(times[name]))
        print(f"{name:10s} {t:8.1f} {fp32 / (t / 1e3):8.2f}x {synth_ms / (synth_ms + t):11.1%} "
              f"{args.batch / ((t + synth_ms) / 1e3):10.1f} {losses[name][-1]:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
