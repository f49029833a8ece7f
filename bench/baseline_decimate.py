"""The quadric edge-collapse decimator before the speed work of issue #12 item 8 (linked-list corners),
gem3d_bench/geometry/decimate.py at commit 49400e4 copied verbatim where it has changed since (``_gather``,
``_qem_decimate``), the rest imported from the package, numba without caching (the bench and tests load this
file by path), the entry named ``decimate_current``: the timing baseline
of the bench below and the reference of tests/test_decimate.py; not used by the package.

Usage: .venv/bin/python bench/baseline_decimate.py [--mc DIR] [--heaviest 10] [--small 4] [--repeats 1]
       [--quality]
Prints per marching-cubes mesh (the ShapeNet fixtures watertighted with max_faces=None, cached in
--mc) the CPU seconds of decimate(v, f, 200_000) and of this baseline, timed in the same run in
alternating order, their ratio, whether the outputs are identical, and with --quality the mean/max
distance of 100k samples of each output to the undecimated surface.
"""
from __future__ import annotations

import numba as nb
import numpy as np

# unchanged since 49400e4: taken from the package (the sorting closedness test was its version then)
from gem3d_bench.geometry.decimate import _collapse_cost, _normal_ok, _sift_down
from gem3d_bench.geometry.decimate import is_closed_consistent_reference as is_closed_consistent


@nb.njit(cache=False)
def _gather(x, vhead, cnext, falive, buf):
    """Live corners of vertex x into buf (dead ones are unlinked); -1 when buf is too small."""
    cnt = 0
    prev = -1
    c = vhead[x]
    while c != -1:
        nxt = cnext[c]
        if falive[c // 3]:
            if cnt == buf.shape[0]:
                return -1
            buf[cnt] = c
            cnt += 1
            prev = c
        elif prev == -1:
            vhead[x] = nxt
        else:
            cnext[prev] = nxt
        c = nxt
    return cnt


@nb.njit(cache=False)
def _qem_decimate(V, F, target, min_cos):
    """Collapse edges (cheapest quadric error first) of a closed manifold mesh until target faces.

    V : (n, 3) float64 (modified) ; F : (m, 3) int64 (modified). Returns falive (m,) bool, valive (n,) bool.
    Topology is kept by the link condition (the two edge endpoints share exactly the two
    opposite vertices, which must keep valence >= 3) and fold-overs are refused by a normal test.
    """
    n, m = V.shape[0], F.shape[0]
    Q = np.zeros((n, 10))
    total_area = 0.0
    for f in range(m):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        e1x, e1y, e1z = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
        e2x, e2y, e2z = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if ln == 0.0:
            continue
        a, b, c = nx / ln, ny / ln, nz / ln
        d = -(a * V[i0, 0] + b * V[i0, 1] + c * V[i0, 2])
        w = 0.5 * ln  # area weight
        total_area += w
        for k in range(3):
            x = F[f, k]
            Q[x, 0] += w * a * a
            Q[x, 1] += w * a * b
            Q[x, 2] += w * a * c
            Q[x, 3] += w * a * d
            Q[x, 4] += w * b * b
            Q[x, 5] += w * b * c
            Q[x, 6] += w * b * d
            Q[x, 7] += w * c * c
            Q[x, 8] += w * c * d
            Q[x, 9] += w * d * d
    w_len = 0.01 * total_area / max(m, 1)
    vhead = np.full(n, -1, np.int64)
    cnext = np.full(3 * m, -1, np.int64)
    val = np.zeros(n, np.int64)
    for c in range(3 * m):
        x = F[c // 3, c % 3]
        cnext[c] = vhead[x]
        vhead[x] = c
        val[x] += 1
    falive = np.ones(m, np.bool_)
    valive = val > 0
    stamp = np.zeros(n, np.int64)
    mark = np.zeros(n, np.int64)
    mark2 = np.zeros(n, np.int64)
    token = 0
    # heap of (cost, key), key = u << 40 | v << 16 | (stamp[u] + stamp[v]) & 0xFFFF: a stale key
    # that happens to pass the stamp test only costs a collapse whose cost is recomputed anyway
    cap = 2 * m + 64
    h = np.empty((cap, 2), np.int64)
    cbuf = np.empty(1)
    cbits = cbuf.view(np.int64)
    nh = 0
    # initial edges: each directed edge (a, b) with a < b appears once in a closed oriented mesh
    for f in range(m):
        for k in range(3):
            a, b = F[f, k], F[f, (k + 1) % 3]
            if a < b:
                cbuf[0], _, _, _ = _collapse_cost(Q, V, a, b, w_len)
                h[nh, 0], h[nh, 1] = cbits[0], (a << 40) | (b << 16)
                nh += 1
    for i in range(nh // 2 - 1, -1, -1):  # heapify
        _sift_down(h, i, nh)
    bufu = np.empty(256, np.int64)
    bufv = np.empty(256, np.int64)
    shared = np.empty(2, np.int64)
    nf = m
    while nf > target and nh > 0:
        e = h[0, 1]
        nh -= 1
        h[0, 0], h[0, 1] = h[nh, 0], h[nh, 1]
        _sift_down(h, 0, nh)
        u, v = e >> 40, (e >> 16) & 0xFFFFFF
        if not (valive[u] and valive[v]) or ((stamp[u] + stamp[v]) & 0xFFFF) != (e & 0xFFFF):
            continue  # stale entry
        cu = _gather(u, vhead, cnext, falive, bufu)
        cv = _gather(v, vhead, cnext, falive, bufv)
        if cu < 0 or cv < 0:
            continue
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            for k in range(3):
                mark[F[f, k]] = token
        ns = 0
        common = 0
        ok = True
        for i in range(cv):
            f = bufv[i] // 3
            if F[f, 0] == u or F[f, 1] == u or F[f, 2] == u:
                if ns == 2:
                    ok = False
                    break
                shared[ns] = f
                ns += 1
            for k in range(3):
                w = F[f, k]
                if w != u and w != v and mark[w] == token and mark2[w] != token:
                    mark2[w] = token
                    common += 1
                    if val[w] <= 3:
                        ok = False
        if not ok or ns != 2 or common != 2:
            continue
        cost, px, py, pz = _collapse_cost(Q, V, u, v, w_len)
        for i in range(cu):
            f = bufu[i] // 3
            if f != shared[0] and f != shared[1] and not _normal_ok(V, F, f, bufu[i] % 3, px, py, pz, min_cos):
                ok = False
                break
        if ok:
            for i in range(cv):
                f = bufv[i] // 3
                if f != shared[0] and f != shared[1] and not _normal_ok(V, F, f, bufv[i] % 3, px, py, pz, min_cos):
                    ok = False
                    break
        if not ok:
            continue
        # collapse v into u at p
        for s_ in range(2):
            f = shared[s_]
            falive[f] = False
            for k in range(3):
                val[F[f, k]] -= 1
        nf -= 2
        last = -1
        for i in range(cv):
            c = bufv[i]
            F[c // 3, c % 3] = u
        c = vhead[v]
        while c != -1:
            last = c
            c = cnext[c]
        if last != -1:
            cnext[last] = vhead[u]
            vhead[u] = vhead[v]
        vhead[v] = -1
        val[u] += val[v]
        val[v] = 0
        valive[v] = False
        V[u, 0], V[u, 1], V[u, 2] = px, py, pz
        Q[u] += Q[v]
        stamp[u] += 1
        # new costs for the edges around u
        cu = _gather(u, vhead, cnext, falive, bufu)
        if cu < 0:
            continue
        if nh + cu + 2 > cap:  # grow the heap
            cap = 2 * cap
            h2 = np.empty((cap, 2), np.int64)
            h2[:nh] = h[:nh]
            h = h2
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            w = F[f, (bufu[i] % 3 + 1) % 3]  # each neighbour follows u in exactly one face
            if mark[w] == token:
                continue
            mark[w] = token
            cbuf[0], _, _, _ = _collapse_cost(Q, V, u, w, w_len)
            j = nh
            h[j, 0], h[j, 1] = cbits[0], (u << 40) | (w << 16) | ((stamp[u] + stamp[w]) & 0xFFFF)
            nh += 1
            while j > 0:  # sift up
                p = (j - 1) // 2
                if h[p, 0] <= h[j, 0]:
                    break
                a0, a1 = h[j, 0], h[j, 1]
                h[j, 0], h[j, 1] = h[p, 0], h[p, 1]
                h[p, 0], h[p, 1] = a0, a1
                j = p
    return falive, valive


def decimate_current(v: np.ndarray, f: np.ndarray, max_faces: int, *, min_cos: float = 0.2):
    """Quadric edge collapse to at most ``max_faces``, keeping topology, closedness and orientation.

    v : (V, 3) float64 ; f : (F, 3) int64, closed, edge-manifold and consistently oriented

    Returns vertices (V', 3) float64, faces (F', 3) int64 and a status: ``ok``, ``partial`` (no
    more valid collapses before the target) or ``skipped`` (input not closed/consistent).
    """
    if not is_closed_consistent(f) or len(v) >= 2**24:
        return v, f, "skipped"
    V = np.array(v, dtype=np.float64, order="C")
    F = np.array(f, dtype=np.int64, order="C")
    falive, _ = _qem_decimate(V, F, int(max_faces), float(min_cos))
    F = F[falive]
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    F = remap[F]
    assert is_closed_consistent(F)
    return V[used], F, "ok" if len(F) <= max_faces else "partial"


# -- bench: the package's decimator against this baseline, timed in the same run ------------------
def _marching_cubes_meshes(shared, cache, limit):
    """(name, vertices, faces) of the ShapeNet fixtures watertighted without the face cap, cached as npz."""
    import glob
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from gem3d_bench.geometry.io import load_mesh
    from gem3d_bench.geometry.normalize import apply, normalization
    from gem3d_bench.geometry.watertight import make_watertight
    import trimesh

    cache.mkdir(parents=True, exist_ok=True)
    files = sorted(glob.glob(str(shared / "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj")))[:limit]
    for p in files:
        name = "_".join(Path(p).parts[-4:-2])
        out = cache / f"{name}.npz"
        if not out.exists():
            m = load_mesh(p)
            c, s = normalization(m.vertices)
            mesh = trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False, validate=False)
            wt, _ = make_watertight(mesh, max_faces=None)
            np.savez(out, vertices=np.asarray(wt.vertices), faces=np.asarray(wt.faces))
    return sorted(cache.glob("*.npz"))


def _surface_distance(v, f, v_ref, f_ref, n, seed):
    """Mean and max distance of n area-uniform samples of (v, f) to the surface (v_ref, f_ref)."""
    from gem3d_bench.geometry.distance import points_mesh_distance

    rng = np.random.default_rng(seed)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    t = tri[pick]
    pts = (1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2]
    d = points_mesh_distance(pts, v_ref, f_ref)
    return float(d.mean()), float(d.max())


def main():
    import argparse
    import sys
    import time
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from gem3d_bench.geometry.decimate import decimate

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--mc", default="/tmp/gem3d_bench_decimate_mc",
                    help="folder of marching-cubes meshes (vertices, faces npz); filled from the fixtures when empty")
    ap.add_argument("--max-faces", type=int, default=200_000)
    ap.add_argument("--heaviest", type=int, default=10, help="the heaviest meshes to time, plus --small light ones")
    ap.add_argument("--small", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--quality", action="store_true",
                    help="also the mean/max distance of 100k samples of each output to the undecimated surface")
    a = ap.parse_args()
    files = sorted(Path(a.mc).glob("*.npz"))
    if not files:
        files = _marching_cubes_meshes(Path(a.shared), Path(a.mc), None)
    if not files:
        print(f"no meshes in {a.mc} and no ShapeNet fixtures under {a.shared}")
        return
    meshes = [(p.stem, np.load(p)) for p in files]
    meshes = [(name, d["vertices"], d["faces"]) for name, d in meshes]
    meshes.sort(key=lambda t: -len(t[2]))
    over = [t for t in meshes if len(t[2]) > a.max_faces]
    pick = over[:a.heaviest] + over[a.heaviest:][-a.small:] if a.small else over[:a.heaviest]
    # compile both outside the timings
    sv, sf = pick[-1][1], pick[-1][2]
    decimate_current(sv, sf, len(sf) // 2)
    decimate(sv, sf, len(sf) // 2)
    print(f"decimate(v, f, {a.max_faces}) on {len(pick)} marching-cubes meshes: CPU seconds (process_time), "
          f"baseline = bench/baseline_decimate.py, same run, order alternating")
    tot_old = tot_new = 0.0
    identical = 0
    q_rows = []
    for i, (name, v, f) in enumerate(pick):
        t_old = t_new = 0.0
        for r in range(a.repeats):
            for which in ((0, 1) if (i + r) % 2 == 0 else (1, 0)):
                t = time.process_time()
                if which == 0:
                    ov, of, ost = decimate_current(v, f, a.max_faces)
                    t_old += time.process_time() - t
                else:
                    nv, nf, nst = decimate(v, f, a.max_faces)
                    t_new += time.process_time() - t
        same = ost == nst and np.array_equal(ov, nv) and np.array_equal(of, nf)
        identical += same
        tot_old += t_old
        tot_new += t_new
        print(f"  {name[:40]:40s} {len(f):8d} -> {len(nf):7d} faces  baseline {t_old / a.repeats:6.3f} s  "
              f"new {t_new / a.repeats:6.3f} s  ratio {t_old / t_new:5.2f}  identical {same}")
        if a.quality:
            qo = _surface_distance(ov, of, v, f, 100_000, seed=i)
            qn = _surface_distance(nv, nf, v, f, 100_000, seed=i)
            q_rows.append((qo, qn))
            print(f"      distance to the undecimated surface (x 1/256): baseline mean {qo[0] * 256:.4f} max "
                  f"{qo[1] * 256:.3f} | new mean {qn[0] * 256:.4f} max {qn[1] * 256:.3f}")
    print(f"total: baseline {tot_old / a.repeats:.3f} s, new {tot_new / a.repeats:.3f} s, ratio {tot_old / tot_new:.2f}; "
          f"identical output on {identical}/{len(pick)}")
    if q_rows:
        q = np.array(q_rows) * 256
        print(f"quality (x 1/256, mean over meshes): baseline mean {q[:, 0, 0].mean():.4f} max {q[:, 0, 1].mean():.3f}"
              f" | new mean {q[:, 1, 0].mean():.4f} max {q[:, 1, 1].mean():.3f}")


if __name__ == "__main__":
    main()
