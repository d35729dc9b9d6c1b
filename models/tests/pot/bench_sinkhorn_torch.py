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

The clouds are `xslider bench sinkhorn`'s own (its SplitMix64 generator, seed 7, drawn again
here), so that both solve the same problem. Every case's divergence and gradient are compared
with a converged f64 reference computed here (log-domain Sinkhorn in float64, every problem to
a marginal error of 1e-10, the gradient through the fixed plans), printed first; its value
equals `xslider bench sinkhorn`'s `reference_divergence`, an independent solve.

Prints one JSON line per case: the median and minimum of the timed runs, and the relative
errors of the divergence and of the gradient (Euclidean norm over both clouds).

    python3 models/tests/pot/bench_sinkhorn_torch.py [--threads 2] [--runs 5] [--only geomloss]
"""
import argparse
import json
import time

import numpy as np
import torch

parser = argparse.ArgumentParser()
parser.add_argument("--threads", type=int, default=2)
parser.add_argument("--runs", type=int, default=5)
parser.add_argument("--only", choices=["torch", "geomloss"], default=None)
args = parser.parse_args()
torch.set_num_threads(args.threads)

n, d = 512, 66
MASK = (1 << 64) - 1


def splitmix64_uniform(seed, count):
    """xslider's `rng::SplitMix64::uniform`: 53 random bits of each output."""
    state, out = seed, np.empty(count)
    for k in range(count):
        state = (state + 0x9E3779B97F4A7C15) & MASK
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        z ^= z >> 31
        out[k] = (z >> 11) * (1.0 / (1 << 53))
    return out


draws = splitmix64_uniform(7, 2 * n * d)
x64 = torch.tensor(draws[: n * d].reshape(n, d), dtype=torch.float64)
y64 = torch.tensor(draws[n * d :].reshape(n, d) + 0.25, dtype=torch.float64)
x0, y0 = x64.float(), y64.float()
eps = float(0.1 * ((x64 * x64).sum(1).mean() + (y64 * y64).sum(1).mean()
                   - 2.0 * (x64.mean(0) * y64.mean(0)).sum()))
log_a = torch.full((n,), -np.log(n), dtype=torch.float32)


def reference():
    """The f64 divergence and gradient: every problem to a marginal error of 1e-10."""
    la = torch.full((n,), -np.log(n), dtype=torch.float64)

    def potentials(c):
        f, g = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
        for _ in range(100000):
            g = -eps * torch.logsumexp(la[:, None] + (f[:, None] - c) / eps, dim=0)
            f_new = -eps * torch.logsumexp(la[None, :] + (g[None, :] - c) / eps, dim=1)
            rows = torch.exp(la + (f - f_new) / eps)
            f = f_new
            if float(((rows - 1.0 / n) ** 2).sum().sqrt()) < 1e-10:
                return f, g
        raise RuntimeError("the reference did not converge")

    def squared(p, q):
        return (p[:, None, :] - q[None, :, :]).pow(2).sum(-1)

    def value(p, q):
        with torch.no_grad():
            f, g = potentials(squared(p, q))
        c = squared(p, q)
        plan = torch.exp(la[:, None] + la[None, :] + (f[:, None] + g[None, :] - c.detach()) / eps)
        # The dual value <a, f> + <b, g>, and <P, C> for the gradient through the fixed plan.
        return f.mean() + g.mean(), (plan * c).sum()

    x, y = x64.clone().requires_grad_(True), y64.clone().requires_grad_(True)
    (vxy, lxy), (vxx, lxx), (vyy, lyy) = value(x, y), value(x, x), value(y, y)
    (lxy - 0.5 * lxx - 0.5 * lyy).backward()
    return float(vxy - 0.5 * vxx - 0.5 * vyy), torch.cat([x.grad, y.grad]).flatten()


reference_value, reference_gradient = reference()
print(json.dumps({"reference_divergence": reference_value, "epsilon": eps}))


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
    return s.item(), torch.cat([x.grad, y.grad]).flatten()


def timed(name, fn, **extra):
    fn()
    times = []
    value = None
    for _ in range(args.runs):
        start = time.perf_counter()
        value, gradient = fn()
        times.append(time.perf_counter() - start)
    times.sort()
    gradient_error = float((gradient.double() - reference_gradient).norm()
                           / reference_gradient.norm())
    print(json.dumps({"case": name, "n": n, "dim": d, "threads": args.threads,
                      "median_s": times[len(times) // 2], "min_s": times[0],
                      "divergence": value,
                      "relative_error": abs(value - reference_value) / abs(reference_value),
                      "gradient_relative_error": gradient_error,
                      "torch_version": torch.__version__, **extra}))


if args.only in (None, "torch"):
    timed("torch log-domain, detached plan, 3 problems x 100 iterations, divergence+gradient",
          torch_divergence)

try:
    import geomloss
except ImportError:
    geomloss = None
if geomloss is not None and args.only in (None, "geomloss"):
    for scaling in (0.5, 0.9):
        loss = geomloss.SamplesLoss("sinkhorn", p=2, blur=float(np.sqrt(eps / 2.0)), debias=True,
                                    scaling=scaling, backend="tensorized")

        def geomloss_divergence():
            x = x0.clone().requires_grad_(True)
            y = y0.clone().requires_grad_(True)
            s = loss(x, y)
            s.backward()
            # geomloss's cost is half of ours: twice its value (and gradient) is ours.
            return 2.0 * s.item(), 2.0 * torch.cat([x.grad, y.grad]).flatten()

        timed(f"geomloss tensorized, scaling {scaling}, divergence+gradient", geomloss_divergence,
              geomloss_version=geomloss.__version__)
