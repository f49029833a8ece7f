"""Render a report to HTML and screenshot it in headless Chromium; check tables and images render.

    .venv/bin/python scripts/report_screenshot.py --out /tmp/report_shot            # synthetic example
    .venv/bin/python scripts/report_screenshot.py --html reports/recon/report.html --out /tmp/shot

Without ``--html`` it builds an example: per-shape recon results of three methods on ShapeNet-like
categories (synthetic numbers), per-genus results, and a small in-memory dataset of procedural
shapes (torus, sphere, capsule, box) with medial points for the gallery. Needs Debian's chromium
(``apt-get install -y chromium``). Prints the render check and the PNG's pixel statistics; exits 1
when an image is broken or the screenshot is blank.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from gem3d_bench.reports import browser
from gem3d_bench.reports.build import make_report

CATS = [("table", "04379243"), ("car", "02958343"), ("chair", "03001627"), ("airplane", "02691156"),
        ("sofa", "04256520"), ("rifle", "04090263"), ("lamp", "03636649"), ("watercraft", "04530566"),
        ("bench", "02828884"), ("speaker", "03691459"), ("mug", "03797390"), ("bathtub", "02808440")]


class ProceduralDataset:
    """A tiny in-memory stand-in for ``open_dataset``: ``.columns`` and ``.shapes(columns=...)``."""

    def __init__(self, ids: list[str], cats: list[tuple[str, str]]):
        import trimesh

        recs = []
        for i, (sid, (cat, syn)) in enumerate(zip(ids, cats)):
            kind = i % 4
            if kind == 0:
                m = trimesh.creation.torus(0.3, 0.1, major_sections=48, minor_sections=24)
                t = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
                med = np.stack([0.3 * np.cos(t), 0.3 * np.sin(t), 0 * t], 1)
            elif kind == 1:
                m = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
                med = np.random.default_rng(i).normal(0, 0.01, (2048, 3))
            elif kind == 2:
                m = trimesh.creation.capsule(height=0.6, radius=0.15)
                med = np.stack([0 * np.arange(2048), 0 * np.arange(2048), np.linspace(-0.3, 0.3, 2048)], 1)
            else:
                m = trimesh.creation.box((0.8, 0.4, 0.2))
                u = np.random.default_rng(i).uniform(-1, 1, (2048, 2))
                med = np.stack([u[:, 0] * 0.3, u[:, 1] * 0.1, 0 * u[:, 0]], 1)
            v = np.asarray(m.vertices, np.float32)
            v = v - (v.max(0) + v.min(0)) / 2
            s = 1.0 / float(np.ptp(v, axis=0).max())
            surf = np.asarray(m.sample(2048, seed=i), np.float32)
            recs.append({"shape_id": sid, "category": cat, "synset": syn, "dataset": "shapenet",
                         "genus": 1 if kind == 0 else 0, "mesh_vertices": v * s,
                         "mesh_faces": np.asarray(m.faces, np.int32),
                         "surface_points": (surf - (v.max(0) + v.min(0)) / 2) * s,
                         "medial_points": (med * s).astype(np.float32)})
        self._df = pd.DataFrame.from_records(recs)
        self.columns = list(self._df.columns)

    def shapes(self, columns=None):
        return self._df[list(columns)].copy() if columns else self._df.copy()


def _write(path: Path, df: pd.DataFrame, method: str) -> None:
    t = pa.Table.from_pandas(df, preserve_index=False)
    meta = {b"gem3d_bench.kind": b"recon_results",
            b"gem3d_bench.meta": json.dumps({"method": method, "eval_frame": "sym_unit_cube",
                                             "conventions": {"chamfer": "3ds2vs"},
                                             "thresholds": {"fscore": 0.02}}).encode()}
    pq.write_table(t.replace_schema_metadata(meta), path)


def example_inputs(d: Path, seed: int = 0) -> tuple[list[Path], list[Path], ProceduralDataset]:
    """(category result files, genus result files, dataset) for three synthetic methods."""
    rng = np.random.default_rng(seed)
    n_per = 12
    rows = [(f"{syn}/{c}{j:03d}", c, syn) for c, syn in CATS for j in range(n_per)]
    genus = rng.choice([-1, 0, 0, 1, 2, 3, 6, 8, 12, 25], len(rows))
    cat_files, genus_files = [], []
    for mi, (meth, q) in enumerate([("3DILG", 1.35), ("3DS2VS", 1.1), ("Ours", 1.0)]):
        cd = 0.011 * q * (1 + 0.04 * np.maximum(genus, 0)) * rng.lognormal(0, 0.15, len(rows))
        f1 = np.clip(1 - 0.03 * q * (1 + 0.05 * np.maximum(genus, 0)) * rng.lognormal(0, 0.2, len(rows)), 0, 1)
        iou = np.clip(0.97 - 0.02 * q * rng.lognormal(0, 0.3, len(rows)), 0, 1)
        status = np.array(["ok"] * len(rows), dtype=object)
        if mi == 0:
            status[[3, 40]] = ["missing", "empty"]
        df = pd.DataFrame({"shape_id": [r[0] for r in rows], "dataset": "shapenet", "category": [r[1] for r in rows],
                           "synset": [r[2] for r in rows], "split": "test", "genus": genus, "source_genus": genus,
                           "status": status, "reason": None, "chamfer_3ds2vs": cd, "fscore": f1, "iou": iou})
        p = d / f"{meth.lower()}_recon.parquet"
        _write(p, df, meth)
        cat_files.append(p)
        genus_files.append(p)
    pick = [rows[i * n_per] for i in range(len(CATS))][:8]
    ds = ProceduralDataset([r[0] for r in pick], [(r[1], r[2]) for r in pick])
    return cat_files, genus_files, ds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--html", type=Path, help="an existing report.html (default: build the example)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--width-small", type=int, default=800, help="second screenshot width")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if browser.find_chromium() is None:
        print("chromium not found: apt-get install -y chromium", file=sys.stderr)
        return 2
    html = a.html
    if html is None:
        files, _, ds = example_inputs(a.out)
        _, written = make_report(files, a.out / "report", by=["category", "genus"], dataset=ds, gallery=8,
                                 published="gem3d")
        html = written["html"]
        print(f"report: {html}")
    ok = True
    for width in sorted({a.width, a.width_small}, reverse=True):
        check = browser.render_check(html, width=width)
        png = browser.screenshot(html, a.out / f"screenshot_{width}.png", width=width, height=a.height)
        stats = browser.png_stats(png)
        print(f"render check at {width} px: {json.dumps(check)}")
        print(f"screenshot: {png} {json.dumps(stats)}")
        ok &= (check["broken"] == 0 and check["images"] > 0 and check["tables"] > 0 and stats["std"] > 0.02
               and not check["body_overflow"] and not check["errors"])
    if check["shapes"]:
        png = browser.screenshot(html, a.out / "viewer.png", width=1000, height=800, fragment="view-0")
        print(f"3D view: {png} {json.dumps(browser.png_stats(png))}")
    print("ok" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
