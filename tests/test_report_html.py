"""The HTML report: self-contained (inline CSS, base64 PNGs, inline viewer script), tables with best
cells, plots, gallery with a WebGL view; rendered in headless Chromium (``make test`` installs
Debian's chromium as root; with ``CI=true`` a missing chromium fails the browser tests)."""
from __future__ import annotations

import base64
import io
import json
import os
import re
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.reports import browser, plots
from gem3d_bench.reports.build import make_report
from gem3d_bench.reports.html import gallery_html


class FakeDataset:
    """The ``open_dataset`` API the gallery uses: ``.columns`` and ``.shapes(columns=...)``."""

    def __init__(self, df: pd.DataFrame, with_columns_attr: bool = True):
        self._df = df
        if with_columns_attr:
            self.columns = list(df.columns)
        self.calls = []

    def shapes(self, columns=None):
        self.calls.append(columns)
        return self._df[list(columns)].copy() if columns else self._df.copy()


def torus(R=0.3, r=0.1, nu=24, nv=12):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, nu, endpoint=False), np.linspace(0, 2 * np.pi, nv, endpoint=False),
                       indexing="ij")
    verts = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)], -1)
    verts = verts.reshape(-1, 3).astype(np.float32)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a, b = i * nv + j, ((i + 1) % nu) * nv + j
    c, d = ((i + 1) % nu) * nv + (j + 1) % nv, i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    t = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
    medial = np.stack([R * np.cos(t), R * np.sin(t), 0 * t], 1).astype(np.float32)
    return verts, faces.astype(np.int32), medial


def fake_dataset(ids, cats, columns=("mesh_vertices", "mesh_faces", "surface_points", "medial_points"), **kw):
    rng = np.random.default_rng(0)
    recs = []
    for k, (sid, cat) in enumerate(zip(ids, cats)):
        v, f, med = torus(0.3 + 0.02 * k)
        rec = {"shape_id": sid, "category": cat, "dataset": "shapenet", "genus": 1, "source_genus": 1,
               "mesh_vertices": v, "mesh_faces": f, "medial_points": med,
               "surface_points": v[rng.integers(0, len(v), 2048)]}
        recs.append({c: rec[c] for c in rec if c in columns or c in ("shape_id", "category", "dataset", "genus",
                                                                        "source_genus")})
    return FakeDataset(pd.DataFrame.from_records(recs), **kw)


def write_recon(path: Path, method: str, ids, cats, cd, f1, genus):
    df = pd.DataFrame({"shape_id": ids, "dataset": "shapenet", "category": cats, "synset": None, "split": "test",
                       "genus": genus, "source_genus": genus, "status": "ok", "reason": None,
                       "chamfer_3ds2vs": cd, "fscore": f1})
    t = pa.Table.from_pandas(df, preserve_index=False)
    meta = {b"gem3d_bench.kind": b"recon_results",
            b"gem3d_bench.meta": json.dumps({"method": method, "frame": "unit_cube"}).encode()}
    pq.write_table(t.replace_schema_metadata(meta), path)
    return path


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.refs, self.tags, self.best_cells, self.ids = [], [], [], 0, set()
        self.scripts = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if tag == "script":
            self.scripts.append(a)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        for key in ("href", "src"):
            if key in a and tag != "img":
                self.refs.append(a[key])
        if tag == "td" and "best" in (a.get("class") or "").split():
            self.best_cells += 1


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("html")
    ids = [f"s{i}" for i in range(8)]
    cats = ["chair"] * 3 + ["airplane"] * 3 + ["mug"] * 2
    genus = [0, 1, 2, 5, 7, 12, -1, 25]
    rng = np.random.default_rng(1)
    files = []
    for m, q in (("Base", 1.3), ("Ours", 1.0)):
        files.append(write_recon(d / f"{m}.parquet", m, ids, cats, 0.01 * q * rng.uniform(0.9, 1.1, 8),
                                 1 - 0.05 * q * rng.uniform(0.9, 1.1, 8), genus))
    ds = fake_dataset(ids[:5], cats[:5])
    tables, written = make_report(files, d / "out", by=["category", "genus"], dataset=ds, gallery=4,
                                  formats_=["html"])
    return tables, written["html"], ds


def test_html_is_self_contained_with_valid_images(report):
    tables, path, _ = report
    text = path.read_text()
    p = _Refs()
    p.feed(text)
    assert "<link" not in text and "@import" not in text and "url(" not in text and "http" not in text
    # scripts: inline only — the viewer and its shapes' JSON data; nothing loaded from anywhere
    assert all("src" not in a for a in p.scripts)
    assert sum(a.get("type") == "application/json" for a in p.scripts) == 4
    assert sum("type" not in a for a in p.scripts) == 1
    # every non-image reference is an in-page anchor that exists
    assert p.refs and all(r.startswith("#") and r[1:] in p.ids for r in p.refs), p.refs
    n_plots = len(tables[0].metrics) + 1  # one bar chart per metric (category) + one genus figure
    assert len(p.imgs) == n_plots + 4
    for src in p.imgs:
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(io.BytesIO(png), format="png")
        assert img.shape[0] > 50 and img.shape[1] > 50 and img[..., :3].std() > 0.01  # not blank
    assert p.tags.count("table") == 3  # two result tables + inputs
    assert p.best_cells == int(sum(t.best.sum() for t in tables)) > 0


def test_html_shows_table_values_and_gallery_captions(report):
    tables, path, _ = report
    text = path.read_text()
    t = tables[0]
    for r in range(len(t.rows)):
        for k in range(len(t.metrics)):
            for m in range(len(t.methods)):
                h = t.ci_text(r, k, m)  # cells with a 95% interval carry "± half-width" in a span
                assert (f">{t.text(r, k, m)}<span class=\"ci\"" if h else f">{t.text(r, k, m)}</td>") in text
    assert "mean (all categories)" in text and "genus ≥ 20" in text
    assert text.count('<figure class="shape" data-shape=') == 4
    assert "s0</b> · chair · genus 1" in text and "CD (3DS2VS) ×10² ↓: Base" in text


def test_gallery_picks_compared_shapes_and_skips_missing_columns(report):
    from gem3d_bench.reports.load import load_many

    tables = report[0]
    ds = fake_dataset(["s0", "zz"], ["chair", "chair"], columns=("surface_points",), with_columns_attr=False)
    results = load_many(sorted((Path(report[1]).parents[1]).glob("*.parquet")))
    out = gallery_html(ds, tables, results, n=5)
    assert out.count('<figure class="shape"') == 1  # only s0 is among the compared shapes
    assert "columns drawn: surface_points" in out
    none = fake_dataset(["s0"], ["chair"], columns=())
    assert "no gallery" in gallery_html(none, tables, results, n=5)


def test_render_shape_validates_and_decimates():
    v, f, med = torus(nu=80, nv=40)
    png = plots.render_shape(vertices=v, faces=f, medial=med[None], max_faces=500)
    assert png[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match=r"medial must be \(N, 3\), got shape \(10, 2\)"):
        plots.render_shape(medial=np.zeros((10, 2)))
    with pytest.raises(ValueError, match="nothing to render"):
        plots.render_shape()
    nv, nf = plots.decimate(v, f, max_faces=500)
    assert 0 < len(nf) <= 500 and nf.max() < len(nv)
    assert (nv.min(0) >= v.min(0) - 1e-6).all() and (nv.max(0) <= v.max(0) + 1e-6).all()
    assert (nf[:, 0] != nf[:, 1]).all() and (nf[:, 1] != nf[:, 2]).all()
    same_v, same_f = plots.decimate(v, f, max_faces=len(f))
    assert len(same_f) == len(f)


def test_gen_report_html_without_dataset(tmp_path):
    doc = {"kind": "gen_results", "schema_version": 1, "method": "A",
           "categories": {"chair": {"synset": "03001627", "metrics": {"mmd_cd": 2e-3, "cov_cd": 0.5},
                                    "counts": {"samples": 30, "references": 10}}}}
    a = tmp_path / "a.json"
    a.write_text(json.dumps(doc))
    doc["method"] = "B"
    doc["categories"]["chair"]["metrics"] = {"mmd_cd": 3e-3, "cov_cd": 0.6}
    b = tmp_path / "b.json"
    b.write_text(json.dumps(doc))
    _, written = make_report([a, b], tmp_path / "o", formats_=["html"])
    text = written["html"].read_text()
    assert "Generation by category" in text and "MMD-CD ×10³ ↓" in text and 'id="gallery"' not in text


def need_chromium() -> None:
    """Skip where chromium is missing, except in CI (``CI=true``), where that is a failure:
    ``make test`` installs it, so a missing browser there means the browser tests never ran."""
    if browser.find_chromium() is not None:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail("CI=true but chromium is not installed (make test installs Debian's chromium as root)")
    pytest.skip("chromium not installed (apt-get install -y chromium, or run make test as root)")


def test_need_chromium_fails_in_ci(monkeypatch):
    monkeypatch.setattr(browser, "find_chromium", lambda: None)
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true but chromium is not installed"):
        need_chromium()
    monkeypatch.setenv("CI", "false")
    with pytest.raises(pytest.skip.Exception, match="chromium not installed"):
        need_chromium()


@pytest.mark.parametrize("width", [1400, 800])
def test_chromium_renders_at_desktop_and_narrow_widths(report, tmp_path, width):
    """What a user sees: every image decodes, no horizontal overflow of the page body (wide tables
    scroll inside their box), no script errors, the 3D view draws, the screenshot is not blank."""
    need_chromium()
    tables, path, _ = report
    check = browser.render_check(path, width=width)
    assert check["broken"] == 0 and check["images"] == len(tables[0].metrics) + 1 + 4
    assert check["tables"] == 3
    assert check["rows"] == sum(len(t.rows) * (1 if t.layout == "wide" else len(t.metrics)) for t in tables)
    assert not check["body_overflow"] and check["width"] <= width, check
    assert check["errors"] == []
    assert check["shapes"] == 4 and check["viewer"]["opened"] and check["viewer"]["webgl"]
    assert check["viewer"]["ink"] > 2000  # the torus and its medial circle, not a blank canvas
    png = browser.screenshot(path, tmp_path / "shot.png", width=width, height=2400)
    stats = browser.png_stats(png)
    assert stats["width"] == width and stats["height"] == 2400
    assert stats["std"] > 0.05 and stats["rows_with_ink"] > 500  # text, tables and plots, not a blank page


def test_chromium_viewer_screenshot_shows_the_shape(report, tmp_path):
    """The 3D view opened from the URL fragment: the dialog's canvas holds mesh-blue and
    medial-red pixels."""
    need_chromium()
    png = browser.screenshot(report[1], tmp_path / "view.png", width=1000, height=800, fragment="view-0")
    a = mpimg.imread(str(png))[..., :3]
    blue = (a[..., 2] > a[..., 0] + 0.12) & (a[..., 2] > 0.4)
    red = (a[..., 0] > 0.6) & (a[..., 1] < 0.4) & (a[..., 2] < 0.35)
    assert blue.sum() > 2000 and red.sum() > 100, (int(blue.sum()), int(red.sum()))


def test_user_strings_are_escaped_in_html(tmp_path):
    """Category and method names with markup stay text: no element, no mathtext, case kept."""
    ids = [f"s{i}" for i in range(4)]
    cats = ["<script>alert(1)</script>", "$x$ | y", "Mug", "mug"]
    files = [write_recon(tmp_path / f"{m}.parquet", m, ids, cats, [0.01, 0.02, 0.03, 0.04], [0.9] * 4, [0] * 4)
             for m in ("A<b>", "B")]
    ds = fake_dataset(["s0"], [cats[0]])
    _, written = make_report(files, tmp_path / "o", formats_=["html", "md", "tex"], dataset=ds, gallery=1)
    text = written["html"].read_text()
    assert "<script>alert" not in text and "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "A<b>" not in text and text.count("A&lt;b&gt;") >= 3  # table header, caption, inputs
    assert ">Mug</td>" in text and ">mug</td>" in text  # case-distinct names are two rows
    md = written["md"].read_text()
    assert "\\<script\\>alert(1)\\</script\\>" in md and "\\$x\\$ \\| y" in md
    tex = (tmp_path / "o" / "category.tex").read_text()
    assert "\\textless{}script\\textgreater{}" in tex and "\\$x\\$ \\textbar{} y" in tex
    p = _Refs()
    p.feed(text)
    assert sum("type" not in a for a in p.scripts) == 1  # only the viewer


# -- end to end on a real preprocessed dataset -------------------------------------------
@pytest.fixture(scope="module")
def demo_dataset(tmp_path_factory):
    """Four of the demo's procedural shapes of known genus, preprocessed by the real pipeline with
    its default stages (no ../shared needed)."""
    pipelines = pytest.importorskip("gem3d_bench.pipelines")
    procedural = pytest.importorskip("gem3d_bench.datasets.procedural")
    d = tmp_path_factory.mktemp("demo")
    meshes = procedural.make_demo_shapes(d / "meshes")
    keep = {"torus_a", "double_torus", "plate_1holes", "plate_3holes", "capsule_a"}  # genus 1, 2, 1, 3, 0
    for p in meshes.rglob("*.ply"):
        if p.stem not in keep:
            p.unlink()
    raw = {"dataset": {"kind": "folder", "root": str(meshes)}, "shard_size": 8, "runner": {"executor": "inline"}}
    pipelines.run_preprocess(raw, d / "ds", progress=False)
    return d / "ds"


def test_report_from_a_preprocessed_dataset(demo_dataset, tmp_path):
    """Recon results keyed by the dataset's own shape ids (synthetic numbers: ``score recon`` is
    not part of this layer), reported by category and genus with the gallery read through
    ``open_dataset``."""
    from gem3d_bench import open_dataset

    info = open_dataset(demo_dataset).shapes(columns=["shape_id", "category", "source_genus"])
    n = len(info)
    rng = np.random.default_rng(3)
    files = []
    for m, q in (("Watertight", 1.0), ("Noisy", 1.4)):
        df = pd.DataFrame({"shape_id": info["shape_id"], "dataset": "folder", "category": info["category"],
                           "synset": None, "split": None, "genus": info["source_genus"],
                           "source_genus": info["source_genus"], "status": "ok", "reason": None,
                           "chamfer_3ds2vs": 0.01 * q * rng.uniform(0.8, 1.2, n),
                           "fscore": 1 - 0.04 * q * rng.uniform(0.8, 1.2, n)})
        t = pa.Table.from_pandas(df, preserve_index=False)
        p = tmp_path / f"{m}.parquet"
        pq.write_table(t.replace_schema_metadata({b"gem3d_bench.kind": b"recon_results"}), p)
        files.append(p)
    from gem3d_bench.cli import main

    out = tmp_path / "rep"
    rc = main(["report", *map(str, files), "--names", "Watertight,Noisy", "--by", "category,genus",
               "--bins", "0,1,3", "--dataset", str(demo_dataset), "--gallery", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    text = (out / "report.html").read_text()
    assert text.count('<figure class="shape" data-shape=') == 3
    assert "columns drawn: surface_points" in text or "columns drawn: mesh_vertices" in text
    if "medial_points" in open_dataset(demo_dataset).columns:
        assert "medial_points" in text and text.count("medial points") >= 1
        if "mesh_faces" in open_dataset(demo_dataset).columns:
            assert "interactive 3D view of its (decimated) mesh and medial points." in text
    doc = json.loads((out / "report.json").read_text())
    cat, gen = doc["tables"]
    assert [r["label"] for r in cat["rows"]][-1] == "mean (all categories)"
    assert [r["label"] for r in gen["rows"]] == ["all", "genus ≥ 0", "genus ≥ 1", "genus ≥ 3"]
    g = info["source_genus"].to_numpy()
    assert [r["count"] for r in gen["rows"]] == [n, int((g >= 0).sum()), int((g >= 1).sum()), int((g >= 3).sum())]
    if browser.find_chromium() is not None:
        check = browser.render_check(out / "report.html")
        assert check["broken"] == 0 and check["images"] == 2 + 1 + 3


def test_report_from_real_score_outputs(demo_dataset, tmp_path):
    """``score recon`` / ``score gen`` outputs on the demo dataset → a per-category report.

    Predictions are the dataset's own surface points plus noise, saved as ``<shape_id>.npy``.
    """
    from gem3d_bench import open_dataset
    from gem3d_bench.cli import main

    df = open_dataset(demo_dataset).shapes(columns=["shape_id", "category", "surface_points"])
    rng = np.random.default_rng(0)
    recon = []
    for name, sigma in (("Small", 0.002), ("Large", 0.01)):
        pred = tmp_path / f"pred_{name}"
        for sid, pts in zip(df["shape_id"], df["surface_points"]):
            p = pred / f"{sid}.npy"
            p.parent.mkdir(parents=True, exist_ok=True)
            np.save(p, (pts + rng.normal(0, sigma, pts.shape)).astype(np.float32))
        out = tmp_path / f"{name}.parquet"
        assert main(["score", "recon", "--pred", str(pred), "--ref", str(demo_dataset), "--out", str(out)]) == 0
        recon.append(out)
    rep = tmp_path / "rep"
    assert main(["report", *map(str, recon), "--names", "Small,Large", "--by", "category", "--out", str(rep),
                 "--format", "md,json,html", "--quiet", "--dataset", str(demo_dataset)]) == 0
    doc = json.loads((rep / "report.json").read_text())
    rows = {r["label"]: r for r in doc["tables"][0]["rows"]}
    assert {"torus", "plate", "mean (all categories)"} <= set(rows)
    cd = rows["mean (all categories)"]["cells"]["chamfer_3ds2vs"]
    # less noise must score the lower Chamfer distance
    assert cd["methods"]["Small"]["best"] and not cd["methods"]["Large"]["best"]
    if browser.find_chromium() is not None:
        assert browser.render_check(rep / "report.html")["broken"] == 0
    gen = []
    for name, sigma in (("Small", 0.002), ("Large", 0.02)):
        samples = tmp_path / f"gen_{name}"
        samples.mkdir()
        for i, pts in enumerate(df.loc[df["category"] == "plate", "surface_points"]):
            np.save(samples / f"s{i}.npy", (pts + rng.normal(0, sigma, pts.shape)).astype(np.float32))
        out = tmp_path / f"{name}_gen.json"
        assert main(["score", "gen", "--samples", str(samples), "--ref", str(demo_dataset), "--category",
                     "plate", "--split", "all", "--out", str(out)]) == 0
        gen.append(out)
    assert main(["report", *map(str, gen), "--names", "Small,Large", "--out", str(tmp_path / "g"),
                 "--format", "md,json", "--quiet"]) == 0
    gdoc = json.loads((tmp_path / "g" / "report.json").read_text())
    assert gdoc["tables"][0]["rows"][0]["label"] == "plate"
    mmd = gdoc["tables"][0]["rows"][0]["cells"]["mmd_cd"]["methods"]
    assert mmd["Small"]["best"] and not mmd["Large"]["best"]


def test_viewer_payload_is_decimated_normalised_and_inert():
    from gem3d_bench.reports import viewer

    v, f, med = torus(nu=240, nv=100)  # 48k faces
    med = np.concatenate([med] * 2)
    d = viewer.shape_payload("s/1", vertices=v, faces=f, medial=med, up="z")
    nf = len(d["f"]) // 3
    assert 0 < nf <= viewer.VIEW_FACES and len(d["f"]) % 3 == 0 and max(d["f"]) < len(d["v"]) // 3
    xyz = np.array(d["v"]).reshape(-1, 3)
    assert np.abs(xyz).max() <= 0.5 + 1e-9 and np.ptp(xyz, axis=0).max() == pytest.approx(1.0, abs=2e-3)
    assert len(d["m"]) // 3 == viewer.VIEW_MEDIAL and d["p"] == [] and d["up"] == "z"
    assert viewer.shape_payload("s/1", vertices=v, faces=f, medial=med)["m"] == \
        viewer.shape_payload("s/1", vertices=v, faces=f, medial=med)["m"]  # seeded by the shape id
    pts = viewer.shape_payload("p", surface=v[:500])
    assert pts["f"] == [] and len(pts["p"]) == 1500
    with pytest.raises(ValueError, match=r"viewer: medial must be \(N, 3\), got shape \(4, 2\)"):
        viewer.shape_payload("x", medial=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="viewer: shape 'x' has nothing to show"):
        viewer.shape_payload("x")
    tag = viewer.payload_script(3, {"id": "</script><!--", "v": []})
    assert tag.count("<") == 2 and json.loads(tag[tag.index(">") + 1:tag.rindex("<")])["id"] == "</script><!--"


def test_footer_states_the_file_size(report):
    text = report[1].read_text()
    m = re.search(r"this file: ([\d.]+) (kB|MB)", text)
    size = len(text.encode("utf-8"))
    assert m, "no size in the footer"
    stated = float(m.group(1)) * (1e3 if m.group(2) == "kB" else 1e6)
    assert abs(stated - size) <= (500 if m.group(2) == "kB" else 5e4)
    assert size < 3e6  # decimated meshes, subsampled points: a few hundred kB, not tens of MB


def test_inputs_show_fields_and_hide_json(report):
    text = report[1].read_text()
    i = text.index('id="inputs"')
    inputs = text[i:]
    assert "<th>frame</th><th>conventions</th><th>counts</th>" in inputs
    assert "<td>unit_cube</td>" in inputs and "8 shapes (8 ok); 2 metrics" in inputs
    assert inputs.count("<details><summary>metadata JSON") == 2
