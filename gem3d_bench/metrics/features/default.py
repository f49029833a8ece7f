"""The default feature extractor: training-free, PointBERT-free, pure numpy.

Each cloud is first put into the unit cube (bounding box centred, longest side 1),
so the features ignore translation and scale. The feature vector concatenates:

* kernel mean embeddings with random Fourier features of a Gaussian kernel at
  four bandwidths (0.05, 0.1, 0.2, 0.4): ``mean_x [cos wᵀx, sin wᵀx] / √K`` for K
  frequencies w ~ N(0, σ⁻² I) per bandwidth — the inner product of two such
  vectors approximates the kernel mean inner product, so Euclidean distances
  approximate a Gaussian-kernel MMD between the clouds;
* shape-distribution histograms (Osada et al. 2002), square-rooted so Euclidean
  distance is the Hellinger distance: D2 (pairwise distances), D1 (distance to the
  centroid), A3 (angles at a point of a triple) and the three axis marginals.

The random frequencies and triples come from a SplitMix64 stream with a fixed
seed implemented here (not numpy's generators, whose streams may change across
versions), so the extractor is the same on every machine. Changing anything
that changes the features must bump ``VERSION``.
"""
from __future__ import annotations

import numpy as np

from . import FeatureExtractor

VERSION = "1"
_SEED = 0x6E3D_BE7C_2024_0005
_MASK = (1 << 64) - 1


def splitmix64_uniform(seed: int, n: int) -> np.ndarray:
    """n uniforms in [0, 1) (float64, 53-bit) from SplitMix64 started at ``seed``."""
    out = np.empty(n, dtype=np.float64)
    s = seed & _MASK
    for i in range(n):  # plain ints: exact 64-bit arithmetic, identical everywhere
        s = (s + 0x9E3779B97F4A7C15) & _MASK
        z = s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        z ^= z >> 31
        out[i] = (z >> 11) * (1.0 / (1 << 53))
    return out


def splitmix64_normal(seed: int, n: int) -> np.ndarray:
    """n standard normals (Box–Muller on :func:`splitmix64_uniform`)."""
    m = (n + 1) // 2
    u = splitmix64_uniform(seed, 2 * m)
    u1 = 1.0 - u[:m]  # (0, 1]: log is finite
    r = np.sqrt(-2.0 * np.log(u1))
    t = 2.0 * np.pi * u[m:]
    return np.concatenate([r * np.cos(t), r * np.sin(t)])[:n]


def to_unit_cube(points: np.ndarray) -> np.ndarray:
    """points (N, 3) float64 → bounding box centred at 0, longest side 1 (degenerate: centred only)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    ext = float((hi - lo).max())
    c = points - (lo + hi) * 0.5
    return c / ext if ext > 0 else c


class DefaultExtractor(FeatureExtractor):
    name = "default"
    version = VERSION
    input_points = None  # any point count; results are comparable only at equal counts
    input_normalization = "unit_cube (bbox centred, longest side 1), applied per cloud"

    bandwidths = (0.05, 0.1, 0.2, 0.4)
    frequencies = 20  # per bandwidth (each gives a cos and a sin feature)
    subset = 512  # points used for D2 / A3
    triples = 4096
    d2_bins = 32
    d1_bins = 16
    a3_bins = 16
    axis_bins = 16

    def __init__(self) -> None:
        k = self.frequencies
        g = splitmix64_normal(_SEED, len(self.bandwidths) * k * 3).reshape(len(self.bandwidths), k, 3)
        self._w = np.concatenate([g[i] / bw for i, bw in enumerate(self.bandwidths)])  # (B*K, 3)
        self._tri_u = splitmix64_uniform(_SEED ^ 0xA3, self.triples * 3).reshape(self.triples, 3)
        self.dim = (2 * len(self.bandwidths) * k + self.d2_bins + self.d1_bins + self.a3_bins
                    + 3 * self.axis_bins)

    def params(self) -> dict:
        return {"seed": _SEED, "bandwidths": list(self.bandwidths), "frequencies": self.frequencies,
                "subset": self.subset, "triples": self.triples,
                "bins": [self.d2_bins, self.d1_bins, self.a3_bins, self.axis_bins]}

    def _hash_extra(self, h) -> None:
        h.update(np.ascontiguousarray(self._w, dtype="<f8").tobytes())

    @staticmethod
    def _hist(values: np.ndarray, bins: int, lo: float, hi: float) -> np.ndarray:
        c, _ = np.histogram(np.clip(values, lo, hi), bins=bins, range=(lo, hi))
        return np.sqrt(c / max(c.sum(), 1))

    def _one(self, pts: np.ndarray) -> np.ndarray:
        x = to_unit_cube(pts)
        n = len(x)
        k = self.frequencies
        proj = x @ self._w.T  # (N, B*K)
        cs = np.cos(proj).mean(axis=0).reshape(len(self.bandwidths), k)
        sn = np.sin(proj).mean(axis=0).reshape(len(self.bandwidths), k)
        rff = (np.concatenate([cs, sn], axis=1) / np.sqrt(k)).ravel()

        idx = np.unique(np.linspace(0, n - 1, min(self.subset, n)).round().astype(np.int64))
        sub = x[idx]
        diff = sub[:, None, :] - sub[None, :, :]
        dist = np.sqrt((diff * diff).sum(axis=-1))[np.triu_indices(len(sub), 1)]
        diag = float(np.sqrt(3.0))
        d2 = self._hist(dist, self.d2_bins, 0.0, diag) if dist.size else np.zeros(self.d2_bins)
        d1 = self._hist(np.linalg.norm(x - x.mean(axis=0), axis=1), self.d1_bins, 0.0, diag / 2)

        t = np.minimum((self._tri_u * len(sub)).astype(np.int64), len(sub) - 1)
        a = sub[t[:, 0]] - sub[t[:, 1]]
        b = sub[t[:, 2]] - sub[t[:, 1]]
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        ok = (na > 0) & (nb > 0)  # a triple repeating a point has no angle
        cos = (a[ok] * b[ok]).sum(axis=1) / (na[ok] * nb[ok])
        a3 = self._hist(np.arccos(np.clip(cos, -1, 1)), self.a3_bins, 0.0, np.pi)

        ax = np.concatenate([self._hist(x[:, j], self.axis_bins, -0.5, 0.5) for j in range(3)])
        return np.concatenate([rff, d2, d1, a3, ax])

    def _extract(self, clouds: np.ndarray) -> np.ndarray:
        return np.stack([self._one(c) for c in clouds])
