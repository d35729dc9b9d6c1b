"""PyTorch's and geomloss's side of `xslider bench sinkhorn`: the debiased Sinkhorn divergence
of two clouds of 512 points in 66 dimensions (uniform in a unit cube, the second shifted by
0.25), epsilon 0.1 x the mean cross cost |x - y|^2, with its gradient with respect to both
clouds, on the CPU with the threads given (default 2).

- `torch log-domain, detached plan`: three log-domain Sinkhorn problems (cross and the two self
  problems) of exactly 100 iterations each with the potentials computed without autograd, then
  the full entropic value through the fixed plans, whose gradient is the envelope theorem's
  (what xslider computes); f32, as xslider's costs.
- `geomloss`: `SamplesLoss("sinkhorn", p=2, blur=sqrt(epsilon / 2), debias=True,
  backend="tensorized")` (geomloss's cost is |x - y|^2 / 2, so its epsilon blur^2 is half of
  ours) with its own epsilon-scaling schedule (`scaling` 0.5, its default, and 0.9), forward and
  backward; f32.

Prints one JSON line per case: the median and minimum of the timed runs.

    python3 models/tests/pot/bench_sinkhorn_torch.py [--threads 2]
"""
import argparse
import json
import time

import numpy as np
import torch

parser = argparse.ArgumentParser()
parser.add_argument("--threads", type=int, default=2)
parser.add_argument("--runs", type=int, default=5)
args = parser.parse_args()
torch.set_num_threads(args.threads)

n, d = 512, 66
rng = np.random.default_rng(7)
x0 = torch.tensor(rng.random((n, d)), dtype=torch.float32)
y0 = torch.tensor(rng.random((n, d)) + 0.25, dtype=torch.float32)
eps = float(0.1 * torch.cdist(x0.double(), y0.double()).pow(2).mean())
log_a = torch.full((n,), -np.log(n), dtype=torch.float32)


def cost(p, q):
    return (p * p).sum(1, keepdim=True) + (q * q).sum(1)[None, :] - 2.0 * p @ q.T


def entropic(p, q, iterations=100):
    """The full entropic value of one problem through its plan, solved without autograd."""
    with torch.no_grad():
        c = cost(p, q)
        f = torch.zeros(n)
        g = torch.zeros(n)
        for _ in range(iterations):
            f = -eps * torch.logsumexp(log_a[None, :] + (g[None, :] - c) / eps, dim=1)
            g = -eps * torch.logsumexp(log_a[:, None] + (f[:, None] - c) / eps, dim=0)
        plan = torch.exp(log_a[:, None] + log_a[None, :] + (f[:, None] + g[None, :] - c) / eps)
    c = cost(p, q)
    # OT_eps = <P, C> + eps KL(P | a b): the plan is fixed, so the gradient is <P, dC>.
    kl = (plan * (torch.log(plan.clamp_min(1e-38)) - log_a[:, None] - log_a[None, :])).sum()
    return (plan * c).sum() + eps * kl


def torch_divergence():
    x = x0.clone().requires_grad_(True)
    y = y0.clone().requires_grad_(True)
    s = entropic(x, y) - 0.5 * entropic(x, x) - 0.5 * entropic(y, y)
    s.backward()
    return s.item()


def timed(name, fn, **extra):
    fn()
    times = []
    value = None
    for _ in range(args.runs):
        start = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - start)
    times.sort()
    print(json.dumps({"case": name, "n": n, "dim": d, "threads": args.threads,
                      "median_s": times[len(times) // 2], "min_s": times[0],
                      "divergence": value, "torch_version": torch.__version__, **extra}))


timed("torch log-domain, detached plan, 3 problems x 100 iterations, divergence+gradient", torch_divergence)

try:
    import geomloss
except ImportError:
    geomloss = None
if geomloss is not None:
    for scaling in (0.5, 0.9):
        loss = geomloss.SamplesLoss("sinkhorn", p=2, blur=float(np.sqrt(eps / 2.0)), debias=True,
                                    scaling=scaling, backend="tensorized")

        def geomloss_divergence():
            x = x0.clone().requires_grad_(True)
            y = y0.clone().requires_grad_(True)
            s = loss(x, y)
            s.backward()
            # geomloss's cost is half of ours: twice its value is our divergence.
            return 2.0 * s.item()

        timed(f"geomloss tensorized, scaling {scaling}, divergence+gradient", geomloss_divergence,
              geomloss_version=geomloss.__version__)
