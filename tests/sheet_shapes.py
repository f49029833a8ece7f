"""Procedural double-sided and fragmented shells for the issue #26 tests (test-side helper, used by the bench too).

All shapes fit the [-0.5, 0.5]^3 frame; gaps are given in frame units.
"""
from __future__ import annotations

import numpy as np


def _grid(n_u, n_v, fn, close_u=False, close_v=False, base=0):
    """Quad grid of n_u x n_v vertices fn(U, W) (U, W in [0, 1]) → vertices (n_u * n_v, 3), faces (T, 3) int64."""
    u = np.arange(n_u) / (n_u if close_u else n_u - 1)
    w = np.arange(n_v) / (n_v if close_v else n_v - 1)
    U, W = np.meshgrid(u, w, indexing="ij")
    v = fn(U, W).reshape(-1, 3)
    idx = np.arange(n_u * n_v).reshape(n_u, n_v) + base
    iu = np.arange(n_u if close_u else n_u - 1)
    iv = np.arange(n_v if close_v else n_v - 1)
    a = idx[np.ix_(iu, iv)]
    b = idx[np.ix_((iu + 1) % n_u, iv)]
    c = idx[np.ix_((iu + 1) % n_u, (iv + 1) % n_v)]
    d = idx[np.ix_(iu, (iv + 1) % n_v)]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, f


def _concat(parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs).astype(np.int64)


def mug(radius=0.25, height=0.6, around=24, patches_around=1, patches_up=1, gap=0.0, handle=True):
    """Open cylinder (side + bottom, open top) and a torus handle crossing the wall once (genus 1).

    patches_around x patches_up > 1 cuts the side into loose patches with cracks ``gap`` wide (arc
    length); the bottom stays one patch. Returns vertices (V, 3) float64, faces (F, 3) int64.
    """
    parts = []
    da = gap / radius  # angular crack
    for i in range(patches_around):
        for j in range(patches_up):
            a0 = 2 * np.pi * i / patches_around + (da / 2 if patches_around > 1 else 0)
            a1 = 2 * np.pi * (i + 1) / patches_around - (da / 2 if patches_around > 1 else 0)
            z0 = -height / 2 + height * j / patches_up + (gap / 2 if j > 0 else 0)
            z1 = -height / 2 + height * (j + 1) / patches_up - (gap / 2 if j < patches_up - 1 else 0)
            n_u = max(2, around // patches_around + 1)
            closed = patches_around == 1

            def side(U, W, a0=a0, a1=a1, z0=z0, z1=z1, closed=closed):
                t = 2 * np.pi * U if closed else a0 + (a1 - a0) * U
                return np.stack([radius * np.cos(t), radius * np.sin(t), z0 + (z1 - z0) * W], -1)

            parts.append(_grid(around if closed else n_u, 4, side, close_u=closed))
    # bottom: a fan, its rim a crack away from the side's lowest row when the side is cut
    rb = radius - (gap if patches_around * patches_up > 1 else 0)
    t = 2 * np.pi * np.arange(around) / around
    vb = np.concatenate([[[0.0, 0.0, -height / 2]], np.stack([rb * np.cos(t), rb * np.sin(t),
                                                             np.full(around, -height / 2)], -1)])
    k = np.arange(around)
    parts.append((vb, np.stack([np.zeros(around, np.int64), 1 + (k + 1) % around, 1 + k], -1)))
    if patches_around * patches_up == 1:  # one piece: the bottom shares the side's lowest ring
        v_side, f_side = parts[0]
        ring = np.arange(around) * 4  # W = 0 row of the side grid
        vb0 = np.concatenate([v_side, [[0.0, 0.0, -height / 2]]])
        c = len(v_side)
        parts = [(vb0, np.concatenate([f_side, np.stack([np.full(around, c), np.roll(ring, -1), ring], -1)]))]
    if handle:
        big, small, pen = 0.17, 0.035, 0.012  # the tube dips pen into the wall: one crossing region
        xc = radius + big - pen

        def tor(U, W):
            a, b = 2 * np.pi * U, 2 * np.pi * W
            rr = big + small * np.cos(b)
            return np.stack([xc + rr * np.cos(a), small * np.sin(b), rr * np.sin(a)], -1)

        parts.append(_grid(16, 8, tor, close_u=True, close_v=True))
    return _concat(parts)


def box_patches(n=4, side=0.8, gap=0.004, sub=2):
    """The surface of a cube cut into 6 n^2 loose square patches with cracks ``gap`` wide (genus 0)."""
    parts = []
    half = side / 2
    base = 0
    for axis in range(3):
        for sign in (-1, 1):
            for a in range(n):
                for b in range(n):
                    u0, u1 = -half + side * a / n + gap / 2, -half + side * (a + 1) / n - gap / 2
                    w0, w1 = -half + side * b / n + gap / 2, -half + side * (b + 1) / n - gap / 2

                    def face(U, W, axis=axis, sign=sign, u0=u0, u1=u1, w0=w0, w1=w1):
                        p = np.zeros(U.shape + (3,))
                        p[..., axis] = sign * half
                        p[..., (axis + 1) % 3] = u0 + (u1 - u0) * U
                        p[..., (axis + 2) % 3] = w0 + (w1 - w0) * W
                        return p

                    v, f = _grid(sub + 1, sub + 1, face)
                    parts.append((v, f))
                    base += len(v)
    return _concat(parts)


def double_sided(v, f, noise=0.0, seed=0, stitch=None):
    """Every face stored twice with opposite orientation.

    noise = 0: the copy uses the same vertices (exact duplicates). noise > 0: the copy has its own
    vertices, moved by N(0, noise) per coordinate (a zero-thickness double layer that a vertex merge
    does not join). stitch : optional (V,) bool, vertices the copy shares with the original (e.g. the
    rims: the two layers then close up into a "solid" thinner than a voxel).
    """
    if noise == 0:
        return v, np.concatenate([f, f[:, ::-1]])
    rng = np.random.default_rng(seed)
    v2 = v + rng.normal(size=v.shape) * noise
    idx = np.arange(len(v)) + len(v)
    if stitch is not None:
        idx[stitch] = np.nonzero(stitch)[0]
    return np.concatenate([v, v2]), np.concatenate([f, idx[f][:, ::-1]])


def boundary_vertices(f, n_vertices):
    """(n_vertices,) bool: vertices on an edge used by one face."""
    e = np.sort(np.stack([f, np.roll(f, -1, axis=1)], 2).reshape(-1, 2), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    out = np.zeros(n_vertices, bool)
    out[u[c == 1].reshape(-1)] = True
    return out


def sphere_patches(n=3, radius=0.4, gap=0.004, sub=4, radial=0.0, seed=0):
    """A sphere cut into 6 n^2 loose patches (an equal-angle cube map: each cube face's n x n cells) with
    cracks about ``gap`` wide (between 1 and 1.3 x ``gap`` along great circles; genus 0, no rim).

    gap < 0: the patches overlap by -gap; radial > 0: each patch on its own sphere, radius + U(-radial,
    radial) (overlapping patches then cross each other: intersections between components)."""
    rng = np.random.default_rng(seed)
    parts = []
    da = gap / radius  # crack, as an angle
    q = np.pi / 4
    for axis in range(3):
        for sign in (-1, 1):
            for a in range(n):
                for b in range(n):
                    a0, a1 = -q + 2 * q * a / n + da / 2, -q + 2 * q * (a + 1) / n - da / 2
                    b0, b1 = -q + 2 * q * b / n + da / 2, -q + 2 * q * (b + 1) / n - da / 2

                    r = radius + (rng.uniform(-radial, radial) if radial > 0 else 0.0)

                    def cell(U, W, axis=axis, sign=sign, a0=a0, a1=a1, b0=b0, b1=b1, r=r):
                        p = np.ones(U.shape + (3,)) * sign
                        p[..., (axis + 1) % 3] = np.tan(a0 + (a1 - a0) * U)
                        p[..., (axis + 2) % 3] = np.tan(b0 + (b1 - b0) * W)
                        return r * p / np.linalg.norm(p, axis=-1, keepdims=True)

                    parts.append(_grid(sub + 1, sub + 1, cell))
    return _concat(parts)
