"""``--dataset objaverse``: the Objaverse 1.0 layout built in tmp_path from the shared GLBs (copied at test
time, never into the repo), licences as data (normalisation, --licenses, counts, attribution)."""
from __future__ import annotations

import gzip
import json
import shutil

import pytest

from gem3d_bench.cli import main
from gem3d_bench.datasets import list_dataset
from gem3d_bench.datasets.base import DatasetError
from gem3d_bench.datasets.licenses import LicenseFilter, license_counts, normalize_license

UIDS = ["0290737f64b14b08b87faa644580f3a9", "9bc465a181f349908b95d030f541663a", "b416732d162e4e4d92ee9a37c65fedbc",
        "db7339a98f464ff38e3c3e32c924ca65", "e2ec7e244a1b4e328c92f57b4709257e"]
SA = "b416732d162e4e4d92ee9a37c65fedbc"  # the one CC-BY-SA-4.0 object


def _gz(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(json.dumps(obj).encode()))


@pytest.fixture()
def objaverse_root(shared_data, tmp_path):
    """glbs/000-000/ (3 objects) and glbs/000-001/ (2), LVIS for two; no metadata files."""
    src = shared_data / "gltf/objaverse-v1"
    if not src.is_dir():
        pytest.skip(f"no {src}")
    root = tmp_path / "objaverse"
    for i, uid in enumerate(UIDS):
        d = root / "glbs" / ("000-000" if i < 3 else "000-001")
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / f"{uid}.glb", d / f"{uid}.glb")
    _gz(root / "lvis-annotations.json.gz", {"lamp": [SA], "bridge": [UIDS[0]]})
    return root


def test_licence_names():
    assert normalize_license("by") == "CC-BY-4.0"
    assert normalize_license("by-nc-sa") == "CC-BY-NC-SA-4.0"
    assert normalize_license("cc0") == "CC0-1.0"
    assert normalize_license("CC-BY-SA-4.0 (http://creativecommons.org/licenses/by-sa/4.0/)") == "CC-BY-SA-4.0"
    assert normalize_license("Creative Commons Attribution-NonCommercial 3.0") == "CC-BY-NC-3.0"
    assert normalize_license("CC-BY") == "CC-BY"  # no version given: none invented
    assert normalize_license("st") == "LicenseRef-Sketchfab-Standard"
    assert normalize_license("something else") == "something else"
    assert normalize_license("  ") is None and normalize_license(None) is None


def test_licence_filter_rules():
    f = LicenseFilter.parse("!*-NC-*,!*-SA-*")
    assert [f.allows(x) for x in ("CC-BY-4.0", "CC-BY-NC-4.0", "CC-BY-SA-4.0", "CC0-1.0", None)] == \
        [True, False, False, True, True]
    k = LicenseFilter.parse("CC-BY-4.0,unknown")
    assert [k.allows(x) for x in ("CC-BY-4.0", "cc-by-4.0", "CC0-1.0", None)] == [True, True, False, True]
    with pytest.raises(ValueError, match="names no licence"):
        LicenseFilter.parse(" , ")
    assert license_counts(["a", None, "b", "a"]) == {"a": 2, "b": 1, "unknown": 1}


@pytest.mark.shared
def test_listing_without_metadata_takes_licences_from_asset_extras(objaverse_root):
    lst = list_dataset("objaverse", str(objaverse_root))
    assert [s.shape_id for s in lst.sources] == UIDS
    by = {s.shape_id: s for s in lst.sources}
    assert by[SA].license == "CC-BY-SA-4.0" and by[SA].category == "lamp"
    assert by[UIDS[0]].category == "bridge" and by[UIDS[1]].category == "objaverse"
    assert license_counts(s.license for s in lst.sources) == {"CC-BY-4.0": 4, "CC-BY-SA-4.0": 1}
    assert by[UIDS[0]].source_title == "Passarela"
    assert by[UIDS[0]].source_author == "EC Estrutural (https://sketchfab.com/billdarosa1)"
    assert by[UIDS[0]].source_url.endswith("passarela-0290737f64b14b08b87faa644580f3a9")
    assert any("asset.extras (5 of 5 found)" in n for n in lst.notes)


@pytest.mark.shared
def test_metadata_uids_and_licence_filter(objaverse_root, tmp_path):
    _gz(objaverse_root / "metadata/000-000.json.gz", {
        UIDS[0]: {"name": "Walkway", "license": "by-nc", "user": {"username": "ec"},
                  "viewerUrl": "https://sketchfab.com/3d-models/x"},
        UIDS[1]: {"name": "Greenhouse", "license": "cc0"}})
    lst = list_dataset("objaverse", str(objaverse_root))
    by = {s.shape_id: s for s in lst.sources}
    assert (by[UIDS[0]].license, by[UIDS[0]].source_title, by[UIDS[0]].source_author) == \
        ("CC-BY-NC-4.0", "Walkway", "ec")  # the metadata wins over asset.extras
    assert by[UIDS[1]].license == "CC0-1.0"
    assert by[UIDS[4]].license == "CC-BY-4.0"  # 000-001 has no metadata file: asset.extras
    kept = list_dataset("objaverse", str(objaverse_root), licenses=["!*-NC-*", "!*-SA-*"])
    assert [s.shape_id for s in kept.sources] == [UIDS[1], UIDS[3], UIDS[4]]
    assert any("--licenses left out 2 shape(s): CC-BY-NC-4.0 1, CC-BY-SA-4.0 1" in n for n in kept.notes)
    ufile = tmp_path / "uids.txt"
    ufile.write_text(f"# subset\n{UIDS[3]}\n\n{UIDS[0]}  # the bridge\nffffffffffffffffffffffffffffffff\n")
    sub = list_dataset("objaverse", str(objaverse_root), uids=str(ufile))
    assert [s.shape_id for s in sub.sources] == [UIDS[0], UIDS[3]]
    assert sub.missing_from_disk == {"uids": 1}


@pytest.mark.shared
def test_object_paths_and_xl_table(objaverse_root, tmp_path):
    paths = {u: f"glbs/{'000-000' if i < 3 else '000-001'}/{u}.glb" for i, u in enumerate(UIDS)}
    paths["0" * 32] = "glbs/000-009/" + "0" * 32 + ".glb"  # listed, not on disk
    _gz(objaverse_root / "object-paths.json.gz", paths)
    table = tmp_path / "xl.csv"
    table.write_text("fileIdentifier,license,source,fileType,sha256,metadata\n"
                     f"https://sketchfab.com/3d-models/x-{UIDS[2]},by-nc-nd,sketchfab,glb,ab,{{}}\n")
    lst = list_dataset("objaverse", str(objaverse_root), metadata=str(table))
    assert len(lst.sources) == 5 and lst.missing_from_disk == {"object-paths": 1}
    by = {s.shape_id: s for s in lst.sources}
    assert by[UIDS[2]].license == "CC-BY-NC-ND-4.0"
    bad = tmp_path / "bad.csv"
    bad.write_text("fileIdentifier,license\nx,y\n")
    with pytest.raises(DatasetError, match=r"bad.csv: Objaverse-XL annotation table needs column\(s\)"):
        list_dataset("objaverse", str(objaverse_root), metadata=str(bad))


def run_cli(capsys, *args):
    """The command line in this process → (exit code, stdout, stderr)."""
    code = main([str(a) for a in args])
    got = capsys.readouterr()
    return code, got.out, got.err


def error_line(code, err) -> str:
    assert code == 2 and "Traceback" not in err, err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err[-2000:]
    return lines[0]


@pytest.mark.shared
def test_malformed_metadata_is_one_line_naming_the_file(objaverse_root, tmp_path, capsys):
    f = objaverse_root / "metadata/000-001.json.gz"
    f.parent.mkdir(parents=True)
    f.write_bytes(gzip.compress(b"{not json"))
    with pytest.raises(DatasetError, match=r"000-001.json.gz: Objaverse metadata is not gzip'd JSON"):
        list_dataset("objaverse", str(objaverse_root))
    code, _, err = run_cli(capsys, "preprocess", "--dataset", "objaverse", "--root", objaverse_root, "--out",
                           tmp_path / "o", "--stages", "load,normalize")
    assert "000-001.json.gz: Objaverse metadata is not gzip'd JSON" in error_line(code, err)
    f.write_bytes(gzip.compress(b"[1, 2]"))
    with pytest.raises(DatasetError, match="is a JSON list, expected an object"):
        list_dataset("objaverse", str(objaverse_root))
    code, _, err = run_cli(capsys, "preprocess", "--dataset", "folder", "--root", objaverse_root, "--uids",
                           tmp_path / "u", "--out", tmp_path / "o2")
    assert "needs dataset.kind objaverse" in error_line(code, err)


@pytest.mark.shared
def test_preprocess_end_to_end_with_licences(objaverse_root, tmp_path, capsys):
    from gem3d_bench.store.reader import open_dataset

    out = tmp_path / "ds"
    code, stdout, err = run_cli(capsys, "preprocess", "--dataset", "objaverse", "--root", objaverse_root, "--out",
                                out, "--stages", "load,normalize", "--executor", "inline", "--json")
    assert code == 0, err[-3000:]
    summary = json.loads(stdout)
    assert summary["licenses"] == {"CC-BY-4.0": 4, "CC-BY-SA-4.0": 1}
    assert "licences in the dataset: CC-BY-4.0 4, CC-BY-SA-4.0 1" in err
    ds = open_dataset(out)
    df = ds.shapes(columns=["shape_id", "dataset", "category", "license", "source_title", "scene_nodes",
                            "scene_meshes", "scene_placements", "input_num_faces", "input_dropped_primitives"])
    assert df["shape_id"].tolist() == UIDS and set(df["dataset"]) == {"objaverse"}
    assert df["license"].tolist() == ["CC-BY-4.0", "CC-BY-4.0", "CC-BY-SA-4.0", "CC-BY-4.0", "CC-BY-4.0"]
    assert df["input_num_faces"].tolist() == [1848, 1486, 13900, 14402, 104]
    assert df["scene_nodes"].tolist()[0] == 14 and df["scene_meshes"].tolist()[0] == 7
    assert df["input_dropped_primitives"].tolist() == [0] * 5
    assert df["source_title"].tolist()[2] == "Foldable Bed Lamp"
    code, stdout, _ = run_cli(capsys, "inspect", out, "--json")
    assert json.loads(stdout)["by_license"] == {"CC-BY-4.0": 4, "CC-BY-SA-4.0": 1}
    code, stdout, _ = run_cli(capsys, "inspect", out)
    assert "shapes per licence" in stdout and "CC-BY-SA-4.0" in stdout
    # --licenses into another folder keeps only the non-share-alike ones
    code, stdout, err = run_cli(capsys, "preprocess", "--dataset", "objaverse", "--root", objaverse_root, "--out",
                                tmp_path / "ds2", "--stages", "load,normalize", "--executor", "inline",
                                "--licenses", "!*-SA-*", "--json")
    assert code == 0, err[-3000:]
    assert json.loads(stdout)["licenses"] == {"CC-BY-4.0": 4}
    assert "--licenses left out 1 shape(s): CC-BY-SA-4.0 1" in err


@pytest.mark.shared
def test_attribution_list_escapes_and_follows_the_results(objaverse_root, tmp_path, capsys):
    from gem3d_bench.pipelines.runner import run_preprocess
    from gem3d_bench.reports.attribution import attribution_markdown, attribution_rows

    out = tmp_path / "ds"
    run_preprocess({"dataset": {"kind": "objaverse", "root": str(objaverse_root)}, "stages": ["load", "normalize"],
                    "runner": {"executor": "inline", "progress": False}}, out, log=lambda m: None)
    rows = attribution_rows(out, [SA, "not-in-dataset"])
    assert rows[0]["license"] == "CC-BY-SA-4.0" and rows[0]["source_title"] == "Foldable Bed Lamp"
    assert rows[1] == {"shape_id": "not-in-dataset", "license": None, "source_title": None, "source_author": None,
                       "source_url": None}
    md = attribution_markdown([{**rows[0], "source_title": "A *bold* | title"}, rows[1]])
    assert "A \\*bold\\* \\| title" in md and "licence CC-BY-SA-4.0" in md
    assert "licence unknown" in md and "Licences: CC-BY-SA-4.0 1, unknown 1" in md
    # report --attribution: the shapes of a recon results file, credited from the dataset
    res = tmp_path / "r.csv"
    res.write_text("shape_id,dataset,category,status,chamfer_3ds2vs\n"
                   f"{SA},objaverse,lamp,ok,0.01\n{UIDS[0]},objaverse,bridge,ok,0.02\n")
    code, stdout, err = run_cli(capsys, "report", res, "--out", tmp_path / "rep", "--format", "md", "--dataset",
                                out, "--attribution", "--quiet")
    assert code == 0, err[-3000:]
    assert "## Attribution" in stdout and "**Foldable Bed Lamp**" in stdout and "**Passarela**" in stdout
    assert "Greenhouse" not in stdout  # not in the results: not shown, not credited
    code, _, err = run_cli(capsys, "report", res, "--out", tmp_path / "rep2", "--attribution")
    assert "--attribution needs --dataset" in error_line(code, err)


@pytest.mark.shared
def test_folder_reader_takes_gltf_licences_from_asset_extras(shared_data):
    root = shared_data / "gltf"
    if not root.is_dir():
        pytest.skip(f"no {root}")
    lst = list_dataset("folder", str(root))
    by = {s.shape_id: s for s in lst.sources}
    assert by[f"objaverse-v1/{SA}"].license == "CC-BY-SA-4.0"
    assert by[f"objaverse-v1/{SA}"].source_title == "Foldable Bed Lamp"
    assert by["khronos/BoxInterleaved"].license is None  # the Khronos samples carry no asset.extras
    assert license_counts(s.license for s in lst.sources) == {"unknown": 14, "CC-BY-4.0": 4, "CC-BY-SA-4.0": 1}


@pytest.mark.shared
def test_load_stage_fills_licence_and_scene_counts_from_the_file(shared_data):
    from gem3d_bench.datasets.base import ShapeSource
    from gem3d_bench.pipelines.stage import ShapeContext
    from gem3d_bench.pipelines.stages.load import LoadConfig, run

    path = shared_data / f"gltf/objaverse-v1/{SA}.glb"
    if not path.is_file():
        pytest.skip(f"no {path}")
    ctx = ShapeContext(source=ShapeSource(shape_id=SA, dataset="folder", source_path=str(path)), seed=0)
    run(ctx, LoadConfig())
    assert ctx.row["license"] == "CC-BY-SA-4.0" and ctx.row["source_author"].startswith("cowc2")
    assert (ctx.row["scene_nodes"], ctx.row["scene_meshes"], ctx.row["scene_placements"]) == (11, 4, 4)
    assert ctx.row["input_num_faces"] == 13900 and ctx.row["input_dropped_primitives"] == 0
    # a licence the listing gave is kept
    ctx = ShapeContext(source=ShapeSource(shape_id=SA, dataset="folder", source_path=str(path), license="CC0-1.0"),
                       seed=0)
    run(ctx, LoadConfig())
    assert "license" not in ctx.row
