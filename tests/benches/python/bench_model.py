"""Times training and inference of the canonical tracker in PyTorch, with the protocol of
xslider's model benchmark, so that the two compare as a ratio on one machine.

    pip install torch
    python tests/benches/python/bench_model.py [--threads N] [--regressor loop|hoisted]
    cargo run --release -- bench model          # the Rust side, same shapes and protocol

The model is `tracker_reference.py` beside this file. The work is that of `models/src/bench.rs`
(`xslider bench model`): random inputs x ~ N(0, 1) of 100 states of 14 samples of 9 channels
and targets ~ N(0, 0.05); a target scale of 0.05; training steps at batch 32 (forward, the scaled
MSE, backward, the gradient's global L2 norm, clipping when `--clip-grad-norm` is above 0,
which the Rust bench leaves at 0, then an Adam step at lr 1e-3 with PyTorch's defaults) and
inference at batch 256 (forward only, no autograd). Each case runs `--warmup` untimed calls,
then `--iters` timed ones, and reports the median (the upper middle for an even count, as the
Rust side takes it), the fastest and the slowest, and sequences per second at the median.

Threads: `torch.set_num_threads(--threads)`, by default the cores this process may use (what
the Rust side's rayon pool gets). Run both in the same minutes on a quiet machine, alternating,
and compare ratios rather than absolute figures; docs/benchmarks.md has the figures measured so
far. Prints JSON with the field names of `xslider bench model`'s report.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tracker_reference import (  # noqa: E402
    CANONICAL_PARAMETERS,
    Tracker,
    TrackerConfig,
    parameter_count,
    scaled_mse,
)


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def timed(name: str, batch: int, warmup: int, iters: int, step, sync) -> dict:
    """The Rust bench's `case`: warm-ups, then the median of the timed calls."""
    first = None
    for _ in range(warmup):
        value = step()
        first = value if first is None else first
    times, last = [], None
    for _ in range(max(iters, 1)):
        start = time.perf_counter()
        last = step()
        sync()
        times.append(time.perf_counter() - start)
    ordered = sorted(times)
    median = ordered[len(ordered) // 2]
    return {
        "case": name,
        "batch": batch,
        "median_s": median,
        "min_s": ordered[0],
        "max_s": ordered[-1],
        "seq_per_s": batch / median,
        "first_value": last if first is None else first,
        "last_value": last,
    }


def clip_global_norm(parameters: list[torch.nn.Parameter], clip: float) -> float:
    """The global L2 norm of the gradients, and clipping to `clip` when it is above 0 and the
    norm exceeds it (the Rust `Adam::update`'s rule)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    if clip > 0 and norm.item() > clip:
        factor = clip / (norm.item() + 1e-6)
        for g in grads:
            g.mul_(factor)
    return norm.item()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=usable_cores(), help="torch.set_num_threads (default: the usable cores)")
    ap.add_argument("--device", default="cpu", help="cpu, or cuda where torch has it")
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--infer-batch", type=int, default=256)
    ap.add_argument("--states", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--clip-grad-norm", type=float, default=0.0, help="0: compute the norm, do not clip (as the Rust bench)")
    ap.add_argument("--regressor", choices=("loop", "hoisted"), default="loop", help="the feedback loop's formulation (tracker_reference.Tracker)")
    ap.add_argument("--cases", default="train,infer", help="comma-separated: train, infer")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    config = TrackerConfig()
    samples = a.states * config.window
    torch.manual_seed(0)
    model = Tracker(config, a.regressor).to(device)
    count = parameter_count(model)
    assert count == CANONICAL_PARAMETERS, f"{count} parameters, expected {CANONICAL_PARAMETERS}"
    scale = torch.tensor([0.05, 0.05], device=device)
    model.target_scale.copy_(scale)
    generator = torch.Generator().manual_seed(1)
    cases = set(a.cases.split(","))
    report = {"parameters": count, "samples_per_sequence": samples}

    if "train" in cases:
        x = torch.randn(a.train_batch, samples, config.channels, generator=generator).to(device)
        y = (0.05 * torch.randn(a.train_batch, a.states, 2, generator=generator)).to(device)
        parameters = list(model.parameters())
        adam = torch.optim.Adam(parameters, lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
        model.train()

        def train_step() -> float:
            adam.zero_grad(set_to_none=True)
            loss = scaled_mse(model(x), y, scale)
            loss.backward()
            clip_global_norm(parameters, a.clip_grad_norm)
            adam.step()
            return loss.item()

        report["train"] = timed("train", a.train_batch, a.warmup, a.iters, train_step, sync)

    if "infer" in cases:
        x = torch.randn(a.infer_batch, samples, config.channels, generator=generator).to(device)
        model.eval()

        def infer_step() -> float:
            with torch.inference_mode():
                return float(model(x)[0].sum())

        report["infer"] = timed("infer", a.infer_batch, a.warmup, a.iters, infer_step, sync)

    print(
        json.dumps(
            {
                "device": a.device,
                "available_parallelism": usable_cores(),
                "torch_threads": torch.get_num_threads(),
                "torch": torch.__version__,
                "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                "python": platform.python_version(),
                "regressor": a.regressor,
                "warmup": a.warmup,
                "iters": a.iters,
                "report": report,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
