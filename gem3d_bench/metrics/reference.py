"""Plain numpy reference implementations: the baselines of ``bench/`` and the oracles of ``tests/``.

Dense and slow on purpose; the fast kernels are checked against these.
"""
from __future__ import annotations

import numpy as np


def numpy_approxmatch(x: np.ndarray, y: np.ndarray) -> float:
    """Fan et al.'s approxmatch + matchcost as a dense float64 numpy transcription, / max(n, m).

    x : (n, 3), y : (m, 3) float. Levels 4^j for j = 7 … -1 on exp(-4^j d²) weights, remaining
    mass on both sides, cost of the plan with unsquared distances.
    """
    n, m = len(x), len(y)
    d2 = ((x[:, None] - y[None]) ** 2).sum(-1)
    d = np.sqrt(d2)
    big = max(n, m)
    rl, rr, cost = np.full(n, big / n), np.full(m, big / m), 0.0
    for j in range(7, -2, -1):
        w = np.exp(-(4.0 ** j) * d2)
        ratio_l = rl / (1e-9 + w @ rr)
        sumr = rr * (ratio_l @ w)
        ratio_r = np.minimum(rr / (sumr + 1e-9), 1.0) * rr
        rr = np.maximum(0.0, rr - sumr)
        plan = w * ratio_l[:, None] * ratio_r[None]
        rl = np.maximum(0.0, rl - plan.sum(1))
        cost += (plan * d).sum()
    return cost / big
