"""POT's side of `xslider bench sinkhorn`: the debiased Sinkhorn divergence of two clouds of
512 points in 66 dimensions (uniform in a unit cube, the second shifted by 0.25), epsilon 0.1 x
the mean cross cost, three log-domain problems of exactly 100 iterations each
(`ot.sinkhorn(..., method="sinkhorn_log")`, numpy, f64; POT's numpy back end has no gradient,
so this times the forward solve alone). Prints JSON: the median of the timed runs.

    python3 models/tests/pot/bench_sinkhorn.py
"""
import json
import time

import numpy as np
import ot

n, d = 512, 66
rng = np.random.default_rng(7)
x = rng.random((n, d))
y = rng.random((n, d)) + 0.25
a = np.full(n, 1.0 / n)
eps = 0.1 * ot.dist(x, y).mean()


def divergence():
    total = 0.0
    for p, q, w in [(x, y, 1.0), (x, x, -0.5), (y, y, -0.5)]:
        cost = ot.dist(p, q)
        plan, log = ot.sinkhorn(a, a, cost, eps, method="sinkhorn_log", numItermax=100, stopThr=0.0, log=True, warn=False)
        total += w * float(np.sum(plan * cost))
    return total


divergence()
times = []
for _ in range(5):
    start = time.perf_counter()
    divergence()
    times.append(time.perf_counter() - start)
times.sort()
print(json.dumps({"case": "POT sinkhorn_log, 3 problems x 100 iterations, forward", "n": n, "dim": d,
                  "median_s": times[len(times) // 2], "min_s": times[0], "pot_version": ot.__version__}))
