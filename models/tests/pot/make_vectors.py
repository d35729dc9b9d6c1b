"""Reference values for xslider's Sinkhorn module, computed by POT.

Run from the repository root (needs `pip install pot numpy`):

    python3 models/tests/pot/make_vectors.py > models/tests/pot/vectors.json

Every case is two point clouds with uniform weights and the squared Euclidean cost
(`ot.dist`, no 1/2); both sides run to a marginal error of 1e-14, so converged values compare.
"""
import json
import sys

import numpy as np
import ot

TIGHT = dict(numItermax=200000, stopThr=1e-14)


def case(name, x, y, eps_relative):
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n, m = len(x), len(y)
    a, b = np.full(n, 1.0 / n), np.full(m, 1.0 / m)
    cxy = ot.dist(x, y)
    eps = float(eps_relative * cxy.mean()) if eps_relative else 1.0
    plan = ot.sinkhorn(a, b, cxy, eps, method="sinkhorn_log", **TIGHT)
    linear = float(ot.sinkhorn2(a, b, cxy, eps, method="sinkhorn_log", **TIGHT))

    def full(p, q, c):
        return float(ot.solve(c, p, q, reg=eps, max_iter=200000, tol=1e-14).value)

    cross = full(a, b, cxy)
    xx = full(a, a, ot.dist(x, x))
    yy = full(b, b, ot.dist(y, y))
    # The plan after exactly three (column, row) updates from zero log-scalings.
    three = ot.sinkhorn(a, b, cxy, eps, method="sinkhorn_log", numItermax=3, stopThr=0.0, warn=False)
    return {
        "name": name,
        "dim": int(x.shape[1]),
        "x": x.ravel().tolist(),
        "y": y.ravel().tolist(),
        "epsilon": eps,
        "plan": plan.ravel().tolist(),
        "plan_after_3_iterations": three.ravel().tolist(),
        "sinkhorn2_linear": linear,
        "solve_value_xy": cross,
        "solve_value_xx": xx,
        "solve_value_yy": yy,
        "divergence_full": cross - 0.5 * (xx + yy),
        "pot_version": ot.__version__,
    }


rng = np.random.default_rng(20261216)
cases = [
    case("2d_3x3", [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], [[0.5, 0.5], [1.5, 0.5], [0.5, 1.5]], 0.5),
    case("2d_5x7", rng.normal(size=(5, 2)), rng.normal(loc=0.7, size=(7, 2)), 0.1),
    case("8d_40x30", rng.normal(size=(40, 8)), rng.normal(scale=1.3, size=(30, 8)) + 0.4, 0.05),
    case("66d_64x48", rng.normal(size=(64, 66)), rng.normal(size=(48, 66)) * 0.9 + 0.2, 0.1),
]
same = rng.normal(size=(20, 3))
cases.append(case("identical_3d_20", same, same, 0.3))
json.dump({"cases": cases}, sys.stdout, indent=1)
sys.stdout.write("\n")
