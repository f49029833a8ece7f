"""The watertight kernel's grid parts (issue #12 item 8 speed-up): every fast kernel against a naive
reference written here, and the whole kernel against the verbatim previous version kept in
bench/baseline_flood.py (outputs bit for bit)."""
import importlib.util
import itertools
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import trimesh
from mesh_damage import cracked_tub
from scipy import ndimage

from gem3d_bench.geometry import closing as C
from gem3d_bench.geometry import diagonals as D
from gem3d_bench.geometry import watertight as W

FACE6 = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]  # _grow's neighbour order
N18 = [d for d in itertools.product((-1, 0, 1), repeat=3) if 0 < sum(map(abs, d)) <= 2]


def _inside(shape, x):
    return all(0 <= c < n for c, n in zip(x, shape))


def _open(blocked, x, y):
    """Naive: the grid edge between 6-adjacent nodes x and y crosses no triangle (bit of the lower end)."""
    if blocked is None:
        return True
    ax = next(a for a in range(3) if x[a] != y[a])
    lo = x if x[ax] < y[ax] else y
    return not (int(blocked[lo]) >> ax) & 1


def _naive_fill(free, blocked=None):
    """BFS from every free border node through free nodes and open edges."""
    out = np.zeros_like(free)
    todo = deque()
    for x in zip(*np.nonzero(free)):
        if any(c == 0 or c == n - 1 for c, n in zip(x, free.shape)):
            out[x] = True
            todo.append(x)
    while todo:
        x = todo.popleft()
        for d in FACE6:
            y = (x[0] + d[0], x[1] + d[1], x[2] + d[2])
            if _inside(free.shape, y) and free[y] and not out[y] and _open(blocked, x, y):
                out[y] = True
                todo.append(y)
    return out


def _random_grid(rng, lo=1, hi=9):
    return tuple(int(n) for n in rng.integers(lo, hi, 3))


def test_fills_match_bfs_with_and_without_blocked_edges():
    rng = np.random.default_rng(0)
    for trial in range(150):
        shape = _random_grid(rng)
        free = rng.random(shape) < rng.uniform(0.3, 0.95)
        blocked = (rng.integers(0, 8, shape) * (rng.random(shape) < 0.3)).astype(np.uint8)
        assert np.array_equal(W._outside_label(free), _naive_fill(free))
        assert np.array_equal(W._flood_outside(free, blocked), _naive_fill(free, blocked))
    # a closed box of blocked nodes keeps its inside out, whatever the grid border does
    free = np.ones((7, 7, 7), bool)
    free[1:6, 1:6, 1:6] = False
    free[2:5, 2:5, 2:5] = True
    got = W._outside_label(free)
    assert got.sum() == 7 ** 3 - 5 ** 3 and not got[3, 3, 3]


def _naive_t6(out, x, blocked):
    """Components (6-adjacency through open edges) of outside ∩ N18(x) holding an open face neighbour."""
    nodes = {(x[0] + d[0], x[1] + d[1], x[2] + d[2]) for d in N18}
    nodes = {y for y in nodes if _inside(out.shape, y) and out[y]}
    seen, count = set(), 0
    for s in nodes:
        if s in seen or sum(abs(a - b) for a, b in zip(s, x)) != 1 or not _open(blocked, x, s):
            continue
        count += 1
        seen.add(s)
        stack = [s]
        while stack:
            a = stack.pop()
            for d in FACE6:
                b = (a[0] + d[0], a[1] + d[1], a[2] + d[2])
                if b in nodes and b not in seen and _open(blocked, a, b):
                    seen.add(b)
                    stack.append(b)
    return count


def _naive_grow(out, free, udf, lo, hi, blocked=None):
    """The closing's growth as its docstring states it: FIFO per level, frontier in scan order."""
    L = C.NUM_LEVELS
    scale = (L - 1) / max(hi - lo, 1e-9)
    queues = [deque() for _ in range(L)]
    for x in itertools.product(*map(range, out.shape)):
        if free[x] and not out[x] and any(
                _inside(out.shape, y) and out[y] for y in ((x[0] + d[0], x[1] + d[1], x[2] + d[2]) for d in FACE6)):
            queues[min(L - 1, max(0, int((float(udf[x]) - lo) * scale)))].append(x)
    top, added = L - 1, 0
    while True:
        while top >= 0 and not queues[top]:
            top -= 1
        if top < 0:
            return added
        x = queues[top].popleft()
        if out[x] or _naive_t6(out, x, blocked) != 1:
            continue
        out[x] = True
        added += 1
        for d in FACE6:
            y = (x[0] + d[0], x[1] + d[1], x[2] + d[2])
            if _inside(out.shape, y) and not out[y] and free[y] and _open(blocked, x, y):
                queues[min(top, max(0, int((float(udf[y]) - lo) * scale)))].append(y)


@pytest.mark.parametrize("use_blocked", [False, True])
def test_grow_matches_the_naive_growth(use_blocked):
    rng = np.random.default_rng(1 + use_blocked)
    for trial in range(25):
        shape = _random_grid(rng, 5, 10)
        udf = rng.uniform(0, 3, shape).astype(np.float32)
        udf[rng.random(shape) < 0.3] = 3.0  # flat stretches: the FIFO order decides there
        blocked = (rng.integers(0, 8, shape) * (rng.random(shape) < 0.15)).astype(np.uint8) if use_blocked else None
        free = _naive_fill(udf > 0.5, blocked)
        core = _naive_fill(udf > 1.5, blocked)
        rest = free & ~core
        lo = float(udf[rest].min()) if rest.any() else 0.0
        want = core.copy()
        n_want = _naive_grow(want, free, udf, lo, 1.5, blocked)
        got = core.copy()
        bl = blocked if use_blocked else np.zeros((1, 1, 1), np.uint8)
        n_got = C._grow(got, free, udf, lo, 1.5, bl, use_blocked, C.t6_table(), C._N18, C._FACE, C._PAIRS,
                        7 * int(rest.sum()) + 1)
        assert n_got == n_want and np.array_equal(got, want)


def test_closing_bookkeeping_matches_numpy_and_scipy():
    rng = np.random.default_rng(3)
    full = np.ones((3, 3, 3), bool)
    for trial in range(150):
        shape = _random_grid(rng)
        plain = rng.random(shape) < rng.uniform(0.2, 0.9)
        out = plain & (rng.random(shape) < rng.uniform(0.3, 1.0))
        udf = rng.uniform(0, 4, shape).astype(np.float32)
        n, lo = C._rest_min(plain, out, udf)
        rest = plain & ~out
        assert n == rest.sum() and lo == (float(udf[rest].min()) if rest.any() else 0.0)
        sealed, n_sealed, stray = C._sealed_nodes(plain, out)
        assert np.array_equal(sealed, plain & ~out) and n_sealed == sealed.sum() and not stray
        assert C._sealed_nodes(plain, out | ~plain)[2] == (~plain).any()
        want = ndimage.label(~plain, structure=full)[1] - ndimage.label(~out, structure=full)[1]
        assert C._sealed_merges(plain, out) == want
    # a ring of solid nodes closed by one sealed node: nothing merges; two solid bars joined by one: one merge
    plain = np.ones((5, 5, 3), bool)
    plain[1, 1:4, 1] = plain[3, 1:4, 1] = False
    out = plain.copy()
    out[2, 2, 1] = False
    assert C._sealed_merges(plain, out) == 1


def _naive_fixes(phi, ratio_diag=0.25, ratio_body=0.1):
    """Both diagonal fixes as plain full scans (every face, then every cube, in scan order)."""
    n = phi.shape
    changed_d = 0
    for ax in range(3):
        u, v = [a for a in range(3) if a != ax]
        for x in itertools.product(*(range(n[a] - (a != ax)) for a in range(3))):
            p00 = x
            p10 = tuple(c + (a == u) for a, c in enumerate(x))
            p01 = tuple(c + (a == v) for a, c in enumerate(x))
            p11 = tuple(c + (a in (u, v)) for a, c in enumerate(x))
            q = [phi[p] for p in (p00, p10, p01, p11)]
            if q[0] > 0 and q[3] > 0 and q[1] < 0 and q[2] < 0:
                a, c, pa, pc, bd = q[0], q[3], p00, p11, q[1] * q[2]
            elif q[1] > 0 and q[2] > 0 and q[0] < 0 and q[3] < 0:
                a, c, pa, pc, bd = q[1], q[2], p10, p01, q[0] * q[3]
            else:
                continue
            if float(a) * float(c) <= ratio_diag * float(bd):
                continue
            if a >= c:
                phi[pa] = np.float32(ratio_diag * float(bd) / float(c))
            else:
                phi[pc] = np.float32(ratio_diag * float(bd) / float(a))
            changed_d += 1
    changed_b = 0
    corners = list(itertools.product((0, 1), repeat=3))
    for x in itertools.product(*(range(m - 1) for m in n)):
        pts = [(x[0] + c[2], x[1] + c[1], x[2] + c[0]) for c in corners]  # corner c: bits (i, j, k) = (c&1, c&2, c&4)
        vals = [phi[p] for p in pts]
        pos = [val > 0 for val in vals]
        if not 2 <= sum(pos) <= 6:
            continue
        lab = ndimage.label(np.array(pos).reshape(2, 2, 2))[0].reshape(-1)  # 6-components inside the cube
        if not any(pos[c] and pos[7 - c] and lab[c] != lab[7 - c] for c in range(4)):
            continue
        cap = np.float32(ratio_body * min(-float(val) for val in vals if not val > 0))
        for p, ok in zip(pts, pos):
            if ok and phi[p] > cap:
                phi[p] = cap
        changed_b += 1
    return changed_d, changed_b


def _random_phi(rng, shape, zeros=False, smooth=False):
    if smooth:  # a smooth field: one-sign stretches along rows, saddles where its surfaces come close
        coarse = rng.normal(size=tuple(max(2, n // 3) for n in shape))
        phi = ndimage.zoom(coarse, [n / c for n, c in zip(shape, coarse.shape)], order=1)
        phi = phi[:shape[0], :shape[1], :shape[2]]
        phi = (phi + 0.3).astype(np.float32)
    else:
        phi = rng.normal(size=shape).astype(np.float32)
    if zeros:
        phi[rng.random(shape) < 0.1] = 0.0
    return phi


def test_diagonal_fixes_visit_only_mixed_cells_but_match_the_full_scan():
    rng = np.random.default_rng(4)
    for trial in range(40):
        phi = _random_phi(rng, _random_grid(rng, 4, 11), zeros=trial % 4 == 0, smooth=trial % 2 == 0)
        want = phi.copy()
        n_want = _naive_fixes(want)
        got = phi.copy()
        n_got = D.separate_diagonal_outside(got), D.separate_body_diagonal_outside(got)
        assert n_got == n_want and np.array_equal(got, want)
    # where a fix could round a value to 0 (tiny negatives), every cell is visited: still the full scan
    phi = _random_phi(rng, (5, 6, 7))
    phi[phi < 0] *= np.float32(1e-25)
    want, got = phi.copy(), phi.copy()
    assert not D._runs_hold(*D.sign_runs(phi)[1:], 0.25, 0.1)
    assert _naive_fixes(want) == (D.separate_diagonal_outside(got), D.separate_body_diagonal_outside(got))
    assert np.array_equal(got, want)


def test_sign_runs_match_numpy():
    rng = np.random.default_rng(5)
    for trial in range(50):
        phi = _random_phi(rng, _random_grid(rng), zeros=trial % 3 == 0)
        phi[rng.random(phi.shape) < 0.02] = np.nan
        (c0, start, tpos, tcls), vmax, mneg = D.sign_runs(phi)
        cls = np.where(phi > 0, 0, np.where(phi < 0, 1, 2)).reshape(-1, phi.shape[2])
        assert np.array_equal(c0, cls[:, 0])
        for r, row in enumerate(cls):
            at = np.nonzero(row[1:] != row[:-1])[0]
            assert np.array_equal(tpos[start[r]:start[r + 1]], at)
            assert np.array_equal(tcls[start[r]:start[r + 1]], row[at + 1])
        assert vmax == np.nanmax(phi)
        assert mneg == (0.0 if (cls == 2).any() else (-phi[phi < 0]).min() if (phi < 0).any() else np.inf)


def test_phi_field_matches_the_numpy_assembly():
    rng = np.random.default_rng(6)
    for trial in range(30):
        shape = _random_grid(rng)
        udf = rng.uniform(0, 2.5, shape).astype(np.float32)
        outside = rng.random(shape) < 0.5
        zone = rng.random(shape) < 0.3
        sealed = ~outside & (rng.random(shape) < 0.2)
        eps = [0.25, 0.5][trial % 2]
        use_zone, use_sealed = trial % 3 != 0, trial % 4 != 0
        want = udf - np.float32(eps)  # bench/baseline_flood.py's make_watertight_old, step by step
        if use_zone:
            want[zone] = udf[zone] - np.float32(0.5)
        deep = ~outside & (udf >= np.float32(eps))
        want[deep] = -udf[deep] - np.float32(eps)
        np.minimum(want, np.float32(-1e-3), out=want, where=~outside)
        if use_sealed:
            np.minimum(want, np.float32(-0.5), out=want, where=sealed)
        phi, c0, start, vmax, mneg, zero = W._phi_field(udf, outside, zone, sealed, np.float32(eps), use_zone,
                                                        use_sealed)
        assert phi.dtype == np.float32 and np.array_equal(phi, want)
        (c0r, startr, _, _), vmaxr, mnegr = D.sign_runs(want)
        assert np.array_equal(c0, c0r) and np.array_equal(start, startr) and vmax == vmaxr
        assert (0.0 if zero else mneg) == mnegr


def test_signed_volume_sign_and_value_as_numpy():
    def numpy_volume(v, f):
        t = v[f]
        return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)

    box = trimesh.creation.box(extents=[1.0, 0.6, 0.4])
    v, f = np.asarray(box.vertices, float) + 0.3, np.asarray(box.faces, np.int64)
    assert W.signed_volume(v, f) == pytest.approx(0.24, rel=1e-12)
    assert W.signed_volume(v, f[:, ::-1].copy()) == pytest.approx(-0.24, rel=1e-12)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)  # zero volume: numpy's formula decides
    ff = np.array([[0, 1, 2], [0, 2, 1]])
    assert W.signed_volume(flat, ff) == numpy_volume(flat, ff)


def test_marching_cubes_as_scikit_image_with_degenerate_faces_removed():
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(7)
    for trial, zeros in enumerate((False, True, False, True)):
        phi = _random_phi(rng, (14, 15, 16), zeros=zeros, smooth=trial >= 2)
        if zeros:  # nodes exactly on the level: vertices coincide, faces degenerate
            phi[rng.random(phi.shape) < 0.2] = 0.0
        v, f, _, _ = marching_cubes(phi, level=0.0, allow_degenerate=False)
        _, fd, _, _ = marching_cubes(phi, level=0.0, allow_degenerate=True)
        assert (len(fd) > len(f)) == zeros  # the test exercises both branches
        (c0, start, tpos, tcls), _, _ = D.sign_runs(phi)
        mask = D.cells_mask(c0, start, tpos, tcls, phi.shape)
        assert mask.mean() < 0.9 or trial < 2  # the smooth fields leave cells out
        for m in (None, mask):
            got_v, got_f = W._marching_cubes(phi, m)
            assert got_v.dtype == np.float64 and got_f.dtype == np.int64
            assert np.array_equal(got_v, v.astype(np.float64)) and np.array_equal(got_f, f.astype(np.int64))


def test_cells_mask_marks_the_far_corner_of_the_two_class_cells():
    rng = np.random.default_rng(8)
    for trial in range(30):
        phi = _random_phi(rng, _random_grid(rng, 2, 10), zeros=trial % 3 == 0, smooth=trial % 2 == 0)
        cls = np.where(phi > 0, 0, np.where(phi < 0, 1, 2))
        n0, n1, n2 = phi.shape
        want = np.zeros(phi.shape, bool)
        for i, j, k in itertools.product(range(n0 - 1), range(n1 - 1), range(n2 - 1)):
            want[i + 1, j + 1, k + 1] = len(np.unique(cls[i:i + 2, j:j + 2, k:k + 2])) > 1
        got = D.cells_mask(*D.sign_runs(phi)[0], phi.shape)
        assert np.array_equal(got, want)


# -- the whole kernel against the verbatim previous version ---------------------------------------
def _baseline():
    spec = importlib.util.spec_from_file_location(
        "bench_baseline_flood", Path(__file__).resolve().parents[1] / "bench" / "baseline_flood.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _open_cup():
    """An open box of single-sheet panels with slits between them (an open input: the closing runs)."""
    return cracked_tub(1.7 / 64)


def test_kernel_bit_identical_to_the_previous_version():
    old = _baseline().make_watertight_old
    shapes = {
        "cup (open: closing)": _open_cup(),
        "torus (closed: thin offset, blocked edges)": trimesh.creation.torus(
            major_radius=0.3, minor_radius=0.08, major_sections=32, minor_sections=16),
        "sheet (open, nothing to seal)": trimesh.Trimesh([[-0.4, -0.3, 0.01], [0.4, -0.3, 0.0], [0.0, 0.35, -0.01]],
                                                         [[0, 1, 2]], process=False),
    }
    seen = {}
    for name, m in shapes.items():
        # defaults; no diagonal fixes and a wider closing; a thin offset on open inputs (closing through
        # blocked edges, sheet nodes)
        for kw in ({}, {"separate_diagonals": False, "close_voxels": 2.0}, {"offset_voxels": 0.25}):
            a, ia = old(m, resolution=64, **kw)
            # issue #26's double layers and gap bridges came after the copy: off here
            b, ib = W.make_watertight(m, resolution=64, double_layers=False, bridge_gaps=False, **kw)
            assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces), (name, kw)
            assert ib["gap_bridges"] == 0 and ib["double_layer_faces"] == 0
            counts = {k: v for k, v in ib.items() if not k.startswith("seconds")
                      and k not in ("input_duplicate_faces", "double_layer_faces", "gap_bridges")}
            assert {k: v for k, v in ia.items() if not k.startswith("seconds")} == counts, (name, kw)
            seen[name, str(kw)] = counts
    # the cases exercise the parts: a sealed crack, a thin closed input, sheets, both fixes
    cup = seen["cup (open: closing)", "{}"]
    assert cup["handles_closed"] == 1 and cup["sealed_nodes"] > 0 and cup["body_fixes"] > 0
    assert seen["cup (open: closing)", "{'offset_voxels': 0.25}"]["diagonal_fixes"] > 0
    assert seen["torus (closed: thin offset, blocked edges)", "{}"]["offset_voxels"] == 0.25
    assert seen["sheet (open, nothing to seal)", "{'offset_voxels': 0.25}"]["sheet_nodes"] > 0
