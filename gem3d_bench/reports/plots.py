"""Matplotlib (Agg) figures of a report, returned as PNG bytes: metric plots and shape renders.

No pyplot state is used (``Figure`` + ``FigureCanvasAgg``), so rendering is thread-safe and never
opens a window.
"""
from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gem3d_bench.reports.tables import MEAN_ALL, Table

PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf")
_DPI = 110


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, metadata={"Software": None})
    return buf.getvalue()


def method_color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def plain(text: object) -> str:
    """A user string as matplotlib plain text: ``$`` escaped so it never starts mathtext."""
    # outside mathtext matplotlib reads only "\\$" specially; other backslashes print as they are
    return " ".join(str(text).splitlines()).replace("$", r"\$")


def _short_row(label: str) -> str:
    if label == MEAN_ALL:
        return "mean (all)"
    if label.startswith("mean ("):
        return "mean (10 largest)" if "10 largest" in label and "of the" not in label else \
            "mean (" + label[6:].split(" of the")[0] + " of 10)"
    return label


def _style(table: Table, m: int) -> dict:
    """Run methods: filled markers; published (paper) columns: hollow markers, dashed lines."""
    paper = table.methods[m] in table.paper_methods
    c = method_color(m)
    return {"color": c, "mfc": "white" if paper else c, "ls": "--" if paper else "-"}


def genus_plot(table: Table) -> bytes:
    """PNG of :func:`genus_figure`."""
    return _png(genus_figure(table))


def genus_figure(table: Table) -> Figure:
    """Small multiples, one panel per metric (display scale) across the table's rows, a line per
    method, at most 3 panels a row and one legend for all."""
    K, M = len(table.metrics), len(table.methods)
    ncols = 1 if K == 1 else 2 if K in (2, 4) else 3
    nrows = int(np.ceil(K / ncols))
    fig = Figure(figsize=(4.4 * ncols, 3.3 * nrows + 0.5), layout="constrained")
    labels = [r.label.replace("genus ", "") for r in table.rows]
    x = np.arange(len(labels))
    for k, spec in enumerate(table.metrics):
        ax = fig.add_subplot(nrows, ncols, k + 1)
        for m, meth in enumerate(table.methods):
            y = table.values[:, k, m] * spec.scale
            if not np.isfinite(y).any():
                continue
            st = _style(table, m)
            ax.plot(x, y, marker="o", lw=2, ms=5, color=st["color"], mfc=st["mfc"], ls=st["ls"], label=plain(meth))
        ax.set_xticks(x, [plain(lab) + f"\nn={table.counts[r, k]}" for r, lab in enumerate(labels)], fontsize=9)
        ax.set_xlabel(plain(table.row_header if table.row_header != "genus" else "genus bin"), fontsize=9.5)
        ax.set_title(plain(f"{spec.label} {spec.info.arrow}"), fontsize=11)
        ax.tick_params(axis="y", labelsize=9)
        ax.grid(alpha=0.3)
        ax.spines[["top", "right"]].set_visible(False)
    handles, names = [], []
    for ax in fig.axes:  # one legend: every method that has a line somewhere
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    if handles:
        fig.legend(handles, names, loc="outside upper center", ncols=min(len(names), 6), frameon=False, fontsize=10)
    return fig


def use_dots(scaled: np.ndarray) -> bool:
    """Dots (axis range stated) instead of bars from zero when the spread of the values is small
    next to their size, so bars would all look the same height."""
    v = np.asarray(scaled, np.float64)
    v = v[np.isfinite(v)]
    if v.size < 2:
        return False
    lo, hi = float(v.min()), float(v.max())
    if lo < 0:
        return False
    return hi > 0 and (hi - lo) / hi < 0.25


def category_plot(table: Table, k: int) -> tuple[bytes, str]:
    """(PNG, axis note) of :func:`category_figure`."""
    fig, note = category_figure(table, k)
    return _png(fig), note


def category_figure(table: Table, k: int) -> tuple[Figure, str]:
    """Metric ``k`` (display scale) per category, one colour per method, the summary rows at the
    right after a gap: bars from zero, or a dot plot when :func:`use_dots` (the axis range is
    then in the returned note). Returns (figure, note on the axis)."""
    spec = table.metrics[k]
    M = len(table.methods)
    rows = list(range(len(table.rows)))
    items = [r for r in rows if table.rows[r].kind != "summary"]
    summ = [r for r in rows if table.rows[r].kind == "summary"]
    pos = np.array(list(np.arange(len(items), dtype=float)) + [len(items) + 0.6 + i for i in range(len(summ))])
    order = items + summ
    vals = table.values[order, k, :] * spec.scale
    bounds = table.ci[order, k, :, :] * spec.scale  # (rows, M, 2) 95% intervals, NaN = none
    dots = use_dots(vals)
    width = 0.8 / M
    fig = Figure(figsize=(min(max(6.5, 0.5 * len(order) * max(M, 2) / 2 + 2.5), 12.5), 4.0), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    for m, meth in enumerate(table.methods):
        y = vals[:, m]
        ok = np.isfinite(y)  # no value: nothing drawn (never a zero-height bar)
        if not ok.any():
            continue
        st = _style(table, m)
        xs = pos + (m - (M - 1) / 2) * width
        if dots:
            ax.plot(xs[ok], y[ok], ls="none", marker="D" if st["mfc"] == "white" else "o", ms=6.5, color=st["color"],
                    mfc=st["mfc"], mew=1.5, label=plain(meth))
        else:
            ax.bar(xs[ok], y[ok], width * 0.92, color=st["mfc"] if st["mfc"] == "white" else st["color"],
                   edgecolor=st["color"], hatch="//" if st["mfc"] == "white" else None, label=plain(meth))
        has = ok & np.isfinite(bounds[:, m]).all(axis=1)
        if has.any():  # error bars: the 95% bootstrap interval of each value that has one
            yerr = np.abs(np.stack([y[has] - bounds[has, m, 0], bounds[has, m, 1] - y[has]]))
            ax.errorbar(xs[has], y[has], yerr=yerr, fmt="none", ecolor="#333", elinewidth=1.0, capsize=2.5,
                        zorder=3)
    ax.set_xticks(pos, [plain(_short_row(table.rows[r].label)) for r in order], rotation=35, ha="right",
                  rotation_mode="anchor", fontsize=9)
    fin = np.concatenate([vals[np.isfinite(vals)], bounds[np.isfinite(bounds)]])
    note = "bars start at zero"
    if dots:
        lo, hi = float(fin.min()), float(fin.max())
        pad = max((hi - lo) * 0.15, abs(hi) * 0.01, 1e-12)
        ax.set_ylim(lo - pad, hi + pad)
        for x in pos[:-1] + 0.5:
            ax.axvline(x, color="#eee", lw=0.8, zorder=0)
        y0, y1 = ax.get_ylim()
        note = f"dot plot: the axis spans {y0:.3g} to {y1:.3g}, not from zero (differences are small next to the values)"
    else:
        ax.set_ylim(0, None)
    ax.set_ylabel(plain(f"{spec.label} {spec.info.arrow}"))
    ax.grid(axis="y", alpha=0.3)
    ax.spines[["top", "right"]].set_visible(False)
    if summ:
        ax.axvline(len(items) - 0.5 + 0.3, color="#999", lw=0.8, ls=":")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(frameon=False, fontsize=9, ncols=min(M, 6), loc="lower left", bbox_to_anchor=(0, 1.0))
    else:
        ax.text(0.5, 0.5, "no finite value to plot", transform=ax.transAxes, ha="center", color="#777")
        note = "no finite value"
    return fig, note


def table_plots(table: Table) -> list[tuple[str, bytes]]:
    """(caption, PNG) for every plot of a table: one genus figure, or one chart per metric."""
    if table.by == "genus":
        return [(f"{table.title}: each metric across genus bins", genus_plot(table))]
    out = []
    for k, s in enumerate(table.metrics):
        png, note = category_plot(table, k)
        out.append((f"{table.title}: {s.label} {s.info.arrow} across categories ({note})", png))
    return out


# -- shape renders -----------------------------------------------------------------------
def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation for display only.

    vertices : (V, 3) float, faces : (F, 3) int → (V', 3) float64, (F', 3) int64 with F' ≤ max_faces
    (cells of a grid over the bounding box merge their vertices; degenerate and duplicate faces go).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) <= max_faces:
        return v, f
    lo = v.min(axis=0)
    ext = float((v.max(axis=0) - lo).max()) or 1.0
    for res in (96, 64, 48, 32, 24, 16, 12):
        cell = np.minimum(((v - lo) / ext * res).astype(np.int64), res - 1)
        key = (cell[:, 0] * res + cell[:, 1]) * res + cell[:, 2]
        uniq, inv = np.unique(key, return_inverse=True)
        nv = np.zeros((len(uniq), 3))
        np.add.at(nv, inv, v)
        nv /= np.bincount(inv, minlength=len(uniq))[:, None]
        nf = inv[f]
        keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
        nf = nf[keep]
        if len(nf):
            _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
            nf = nf[np.sort(first)]
        if len(nf) <= max_faces:
            return nv, nf
    step = int(np.ceil(len(nf) / max_faces))  # still too many: keep every step-th face
    return nv, nf[::step]


def _to_plot_frame(p: np.ndarray, up: str) -> np.ndarray:
    """Rotate so that the shape's up axis is matplotlib's z (ShapeNet is y-up: (x, y, z) → (x, -z, y))."""
    p = np.asarray(p, np.float64)
    if up == "y":
        return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)
    return p


def _setup_ax(ax, pts: np.ndarray, title: str, azim: float) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c, r = (lo + hi) / 2, float((hi - lo).max()) / 2 * 1.02 or 0.5
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1), zoom=1.25)
    ax.view_init(elev=22, azim=azim)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9, pad=0)


def _points(a, name: str) -> np.ndarray | None:
    """(..., 3) → finite (N, 3) float64, or None when absent/empty."""
    if a is None:
        return None
    a = np.asarray(a, np.float64)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"render_shape: {name} must be (N, 3), got shape {a.shape}")
    a = a.reshape(-1, 3)
    a = a[np.isfinite(a).all(axis=1)]
    return a if len(a) else None


def render_shape(*, vertices=None, faces=None, surface=None, medial=None, up: str = "y",
                 max_faces: int = 8000) -> bytes:
    """PNG of a shape: the (decimated, flat-shaded) mesh or its surface points, and its medial
    points as a scatter over a faint surface.

    vertices : (V, 3), faces : (F, 3), surface : (N, 3), medial : (P, 3) — any may be None
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    vertices, surface, medial = (_points(a, n) for a, n in ((vertices, "vertices"), (surface, "surface"),
                                                             (medial, "medial")))
    if faces is not None:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[-1] != 3:
            raise ValueError(f"render_shape: faces must be (F, 3), got shape {faces.shape}")
    has_mesh = vertices is not None and faces is not None and len(faces) > 0
    panels = (["surface"] if has_mesh or surface is not None else []) + (["medial"] if medial is not None else [])
    if not panels:
        raise ValueError("render_shape: nothing to render (no mesh, surface points or medial points)")
    fig = Figure(figsize=(2.6 * len(panels), 2.7))
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.93, wspace=0)
    ref_pts = None
    if has_mesh:
        v, f = decimate(vertices, faces, max_faces)
        v = _to_plot_frame(v, up)
        ref_pts = v
    elif surface is not None:
        ref_pts = _to_plot_frame(surface, up)
    med = _to_plot_frame(medial, up) if medial is not None else None
    azim = 122.0 if up == "y" else -58.0  # ShapeNet models face +z: look at their front
    for i, kind in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d", computed_zorder=False)
        if kind == "surface":
            if has_mesh:
                tri = v[f]
                n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
                light = np.array([-0.35, -0.6, 0.72])
                shade = 0.35 + 0.65 * np.abs(n @ (light / np.linalg.norm(light)))
                base = np.array([0.55, 0.68, 0.85])
                colors = np.clip(base[None] * shade[:, None], 0, 1)
                ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolors="none", linewidths=0))
                _setup_ax(ax, v, "mesh", azim)
            else:
                s = ref_pts
                ax.scatter(s[:, 0], s[:, 1], s[:, 2], s=1.5, c=s[:, 2], cmap="Blues", vmin=s[:, 2].min() - 0.3 *
                           np.ptp(s[:, 2]), depthshade=True, linewidths=0)
                _setup_ax(ax, s, "surface points", azim)
        else:
            if ref_pts is not None:
                bg = ref_pts if len(ref_pts) <= 3000 else ref_pts[:: int(np.ceil(len(ref_pts) / 3000))]
                ax.scatter(bg[:, 0], bg[:, 1], bg[:, 2], s=0.8, c="#8a96a6", alpha=0.22, linewidths=0)
            ax.scatter(med[:, 0], med[:, 1], med[:, 2], s=2.5, c=med[:, 2], cmap="autumn", linewidths=0,
                       depthshade=False, vmin=med[:, 2].min() - 1e-9, vmax=med[:, 2].max() + 1e-9)
            _setup_ax(ax, ref_pts if ref_pts is not None else med, "medial points", azim)
    return _png(fig)
