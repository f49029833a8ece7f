"""F-score of two point sets at a distance threshold (Tatarchenko et al. 2019; 3DShape2VecSet; GEM3D).

precision = share of points of x whose nearest point of y is *strictly closer* than
``threshold``; recall = share of points of y strictly closer than ``threshold`` to x;
F1 = 2 P R / (P + R), defined as 0 when P = R = 0. Strict ``<`` follows 3DShape2VecSet's
evaluation; for continuous samples the boundary has measure zero, so ``<`` and ``<=`` differ
only on hand-made inputs (the tests pin the strict case).

GEM3D's protocol: threshold 0.02 in the [-1, 1]^3 frame (1% of the cube side), i.e. 0.01 in
the [-0.5, 0.5]^3 frame. ``x`` is the prediction and ``y`` the reference.

Names: this module's ``precision`` (share of *predicted* points near the reference; Tatarchenko et
al.'s naming) is what 3DShape2VecSet's evaluation code calls ``recall``, and its ``recall`` (share
of *reference* points near the prediction) is their ``precision``; F1 is the same number.
:data:`NAMING_NOTE` says so in result metadata.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._validate import as_point_pair, check_positive, finish
from .chamfer import nearest_neighbor

PAPER_THRESHOLD = 0.02  # in the [-1, 1]^3 frame
NAMING_NOTE = ("precision = share of predicted points within the threshold of the reference, recall = share of "
               "reference points within the threshold of the prediction (Tatarchenko et al.); 3DShape2VecSet's "
               "evaluation code names them the other way round (its 'recall' is this precision, its 'precision' "
               "is this recall); fscore (F1) is the same under both namings")


class FScore(NamedTuple):
    """fscore, precision, recall : (B,) float64 or 0-d float64 each."""

    fscore: np.ndarray
    precision: np.ndarray
    recall: np.ndarray


def fscore_from_sqdist(d2_xy: np.ndarray, d2_yx: np.ndarray, threshold: float) -> tuple[float, float, float]:
    """d2_xy : (N,) squared NN distances x→y, d2_yx : (M,) y→x → (F1, precision, recall)."""
    t2 = threshold * threshold
    p = float(np.mean(d2_xy < t2))
    r = float(np.mean(d2_yx < t2))
    f = 0.0 if p + r == 0 else 2.0 * p * r / (p + r)
    return f, p, r


def fscore(x, y, *, threshold: float, x_lengths=None, y_lengths=None, backend: str | None = None) -> FScore:
    """F-score, precision and recall of prediction x against reference y.

    x : (B, N, 3) or (N, 3) float (numpy or torch); y : (B, M, 3) or (M, 3)
    threshold : distance (same units as the points), strict: a point counts when d < threshold
    x_lengths, y_lengths : optional (B,) int for padded clouds

    Returns FScore(fscore, precision, recall), each (B,) float64 or 0-d float64.
    """
    t = check_positive(threshold, "threshold")
    xa, ya, xl, yl, batched = as_point_pair(x, y, x_lengths, y_lengths)
    dxy, _ = nearest_neighbor(xa, ya, x_lengths=xl, y_lengths=yl, backend=backend)
    dyx, _ = nearest_neighbor(ya, xa, x_lengths=yl, y_lengths=xl, backend=backend)
    out = np.array([fscore_from_sqdist(dxy[i, :xl[i]], dyx[i, :yl[i]], t) for i in range(len(xa))])
    return FScore(finish(out[:, 0], batched), finish(out[:, 1], batched), finish(out[:, 2], batched))
