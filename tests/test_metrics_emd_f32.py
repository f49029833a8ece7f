"""The float32-weight approximate EMD kernel (``pairwise_emd(..., precision="float32")``, issue #24).

Its reference is the float64 kernel (``emd_gather.approx_match_cost_gathered``, the default), itself tested against
the previous kernel and the dense numpy transcription (tests/test_metrics_emd_gather.py).
"""
from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from gem3d_bench.metrics import pairwise_emd
from gem3d_bench.metrics.emd_f32 import CUTOFF32, F32_EMD_RTOL, exp_neg32
from gem3d_bench.metrics.reference import numpy_approxmatch

from emd_cases import emd_cases, surface


def _both(x, y):
    S, R = x[None], y[None]
    return (pairwise_emd(S, R, method="approx", precision="float32")[0, 0],
            pairwise_emd(S, R, method="approx")[0, 0])


@pytest.mark.parametrize("name,x,y", list(emd_cases()), ids=[c[0] for c in emd_cases()])
def test_float32_weights_within_tolerance_of_float64_kernel(name, x, y):
    f32, f64 = _both(x, y)
    assert f32 == pytest.approx(f64, rel=F32_EMD_RTOL, abs=1e-300), name
    if len(x) * len(y) <= 300 * 300:
        assert f32 == pytest.approx(numpy_approxmatch(x, y), rel=F32_EMD_RTOL), name


def test_it_is_the_float32_kernel_that_ran():
    rng = np.random.default_rng(1)
    f32, f64 = _both(surface(rng, "torus", 700), surface(rng, "ellipsoid", 650))
    assert f32 != f64 and abs(f32 - f64) < 1e-7 * f64  # differs, well within the tolerance


def test_hand_computed_single_points():
    # one point each, 0.1 apart: as in tests/test_metrics_emd_gather.py, the cost is the moved mass (<= 1) times
    # the distance 0.1 (float32 square root), and the flat levels move all but a negligible rest
    f32, _ = _both(np.zeros((1, 3)), np.array([[0.1, 0.0, 0.0]]))
    assert 0.1 * (1 - 1e-6) < f32 <= 0.1 * (1 + 2e-8)


@nb.njit
def _exp32_array(z, out):
    for i in range(z.shape[0]):
        out[i] = exp_neg32(z[i])


def test_exp_neg32_against_numpy():
    z = np.concatenate([-np.geomspace(1e-8, 86.9, 5000), [0.0, -0.5, -1.0]]).astype(np.float32)
    got = np.empty_like(z)
    _exp32_array(z, got)  # float32 in, float32 out
    ref = np.exp(z.astype(np.float64))
    assert np.max(np.abs(got - ref) / ref) < 3e-7
    assert exp_neg32(np.float32(CUTOFF32 - 0.5)) == 0.0 and exp_neg32(np.float32(-1e4)) == 0.0
    assert exp_neg32(np.float32(0.0)) == 1.0


def test_independent_of_layout_batch_position_and_threads():
    rng = np.random.default_rng(7)
    x, y = surface(rng, "torus", 500), surface(rng, "ellipsoid", 450)
    S = np.stack([rng.random((500, 3)), x])
    R = np.zeros((3, 450, 3))
    R[0], R[1], R[2] = rng.random((450, 3)), y, rng.random((450, 3))
    ref = pairwise_emd(S, R, method="approx", precision="float32", n_threads=2)
    one = pairwise_emd(S, R, method="approx", precision="float32", n_threads=1)
    assert np.array_equal(ref, one)
    big = np.zeros((3, 900, 6))
    big[:, ::2, ::2] = R
    got = pairwise_emd(np.asfortranarray(S), big[:, ::2, ::2], method="approx", precision="float32")
    assert np.array_equal(got, ref)
    alone = pairwise_emd(x[None], y[None], method="approx", precision="float32")
    assert alone[0, 0] == ref[1, 1]  # the pair's position in the matrix does not matter
    # padding: a shorter cloud padded with anything gives its own value
    Rp = np.full((1, 470, 3), 7.0)
    Rp[0, :450] = y
    padded = pairwise_emd(x[None], Rp, method="approx", precision="float32", R_lengths=np.array([450]))
    assert padded[0, 0] == ref[1, 1]


def test_bad_precision_arguments():
    x = np.zeros((1, 4, 3))
    with pytest.raises(ValueError, match=r"precision 'float32' applies to method='approx' only"):
        pairwise_emd(x, x, method="exact", precision="float32")
    with pytest.raises(ValueError, match=r"precision"):
        pairwise_emd(x, x, method="approx", precision="float16")


def test_set_metrics_and_score_pairs_take_the_float32_variant_by_name():
    """emd="approx_f32" (score gen / score recon --emd approx_f32) is the float32-weight kernel: each pair within
    F32_EMD_RTOL of "approx" in the same argument order, the set metrics within it too, the method recorded."""
    from gem3d_bench.metrics.emd import emd_approx_pair
    from gem3d_bench.metrics.generative import emd_pair_function, generative_point_metrics_detailed
    from gem3d_bench.metrics.registry import lookup

    rng = np.random.default_rng(7)
    s = rng.normal(size=(5, 256, 3)) * [1.0, 0.5, 0.3]
    r = rng.normal(size=(6, 256, 3)) * [0.8, 0.6, 0.3] + 0.1
    fn, backend = emd_pair_function("approx_f32")
    assert "float32" in backend
    for a, b in ((s[0], r[0]), (r[1], s[2])):
        want = emd_approx_pair(a, b)
        assert fn(a, b) == pytest.approx(want, rel=F32_EMD_RTOL)
    assert abs(fn(s[0], r[0]) - fn(r[0], s[0])) > 1e-12  # the approximate matcher is not symmetric: order kept
    f64 = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx")
    f32 = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx_f32")
    assert f32.metrics["mmd_emd"] == pytest.approx(f64.metrics["mmd_emd"], rel=F32_EMD_RTOL)
    assert f32.metrics["cov_emd"] == f64.metrics["cov_emd"] and f32.metrics["1nna_emd"] == f64.metrics["1nna_emd"]
    assert f32.details["emd"]["method"] == "approx_f32"
    assert lookup("emd_approx_f32").higher_is_better is False and "f32" in lookup("emd_approx_f32").label
    with pytest.raises(ValueError, match="emd must be 'exact', 'approx', 'approx_f32' or None, got 'f16'"):
        generative_point_metrics_detailed(s, r, chamfer=None, emd="f16")


def test_score_recon_names_the_float32_column_and_fills_it(tmp_path):
    import trimesh

    from gem3d_bench.scoring.config import ReconConfig
    from gem3d_bench.scoring.predictions import Prediction
    from gem3d_bench.scoring.recon_metrics import metric_names, score_pair

    cfg = ReconConfig(pred=str(tmp_path), ref=str(tmp_path), emd="approx_f32")
    assert metric_names(cfg)["emd_approx_f32"] == "emd_approx_f32"
    box = trimesh.creation.box((1.0, 0.8, 0.6))
    ref = Prediction(vertices=np.asarray(box.vertices, float), faces=np.asarray(box.faces, np.int64))
    pred = Prediction(vertices=np.asarray(box.vertices, float) * 1.05, faces=np.asarray(box.faces, np.int64))
    out, _ = score_pair(ref, pred, cfg, np.random.default_rng(0))
    out64, _ = score_pair(ref, pred, ReconConfig(pred=str(tmp_path), ref=str(tmp_path), emd="approx"), np.random.default_rng(0))
    assert out["emd_approx_f32"] == pytest.approx(out64["emd_approx"], rel=F32_EMD_RTOL)
    assert out["emd_approx_f32"] > 0.005  # a 5 % larger box is not matched onto itself
