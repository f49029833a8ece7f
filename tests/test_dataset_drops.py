"""Issue #19, defects 12 and 13 (the readers): damaged Thingi10K metadata ends with one line naming file and
line; the folder reader follows symlinks and counts the links that lead nowhere; ShapeNet models listed in two
splits are counted, kept in the held-out split, and refused with ``--strict-splits``."""
from __future__ import annotations

import json
import os
import subprocess

import pytest
import trimesh

from pipeline_helpers import cli, one_error_line

from gem3d_bench.cli import main
from gem3d_bench.datasets import list_dataset
from gem3d_bench.datasets.base import DatasetError
from gem3d_bench.datasets.shapenet import SPLITS, read_split_memberships
from gem3d_bench.datasets.thingi10k import read_metadata
from gem3d_bench.pipelines import run_preprocess
from gem3d_bench.pipelines.config import resolve_config

FAST = ["--stages", "load,normalize", "--executor", "inline", "--workers", "1"]


def box(path, k=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=(1 + 0.1 * k, 1, 0.5)).export(path)


def run(*args):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=300)




# -- Thingi10K metadata -----------------------------------------------------------------------------
GEO_HEADER = "file_id,num_vertices,euler_characteristic,num_connected_components,num_boundary_edges,vertex_manifold"
SUMMARY_HEADER = "ID,Thing ID,License"


def thingi(tmp_path, geometry: bytes | None = None, summary: bytes | None = None):
    root = tmp_path / "thingi"
    box(root / "raw_meshes" / "1.stl")
    box(root / "raw_meshes" / "2.stl", 1)
    meta = root / "metadata"
    meta.mkdir()
    (meta / "geometry_data.csv").write_bytes(geometry if geometry is not None else
                                             f"{GEO_HEADER}\n1,8,2,1,0,1\n2,8,0,1,0,1\n".encode())
    (meta / "input_summary.csv").write_bytes(summary if summary is not None else
                                             f"{SUMMARY_HEADER}\n1,10,CC-BY\n2,11,CC0\n".encode())
    return root


def test_thingi_good_metadata_gives_genus_and_license(tmp_path):
    lst = list_dataset("thingi10k", str(thingi(tmp_path)))
    assert [(s.shape_id, s.source_genus, s.license) for s in lst.sources] == [("1", 0, "CC-BY"), ("2", 1, "CC0")]


@pytest.mark.parametrize("geometry,msg", [
    # a truncated row: csv gives None for the missing fields (a TypeError traceback before)
    (f"{GEO_HEADER}\n1,8,2,1,0,1\n2,8,0\n", r"geometry_data.csv:3: row has 3 field\(s\), the header has 6"),
    (f"{GEO_HEADER}\n1,8,2,1,0,1,7\n", r"geometry_data.csv:2: row has 7 field\(s\), the header has 6"),
    (f"{GEO_HEADER}\n1,8,two,1,0,1\n", r"geometry_data.csv:2: euler_characteristic must be an integer, got 'two'"),
    (f"{GEO_HEADER}\n1,8,2,1,0,1\n2,8,0,1,,1\n", r"geometry_data.csv:3: num_boundary_edges must be an integer, got ''"),
    (f"{GEO_HEADER}\n1,8,2,1.5,0,1\n", r"geometry_data.csv:2: num_connected_components must be an integer, got '1.5'"),
    (f"{GEO_HEADER}\n1,8,nan,1,0,1\n", r"geometry_data.csv:2: euler_characteristic must be an integer, got 'nan'"),
    (f"{GEO_HEADER}\n ,8,2,1,0,1\n", r"geometry_data.csv:2: empty file_id"),
    ("file_id,euler_characteristic\n1,2\n",
     r"geometry_data.csv: metadata needs column\(s\) \['num_connected_components', 'num_boundary_edges', "
     r"'vertex_manifold'\]"),
    (f'{GEO_HEADER}\n1,8,2,1,0,1\n"2,8,0,1,0,1\n', r"geometry_data.csv:\d+: (malformed CSV|row has)"),
])
def test_damaged_geometry_data_names_file_and_line(tmp_path, geometry, msg):
    root = thingi(tmp_path, geometry=geometry.encode())
    with pytest.raises(DatasetError, match=msg):
        list_dataset("thingi10k", str(root))


def test_invalid_utf8_in_thingi_metadata_names_the_line(tmp_path):
    bad = f"{GEO_HEADER}\n1,8,2,1,0,1\n2,8,0,1,0,1 \xe9t\xe9\n".encode("latin-1")
    with pytest.raises(DatasetError, match=r"geometry_data.csv:3: metadata is not UTF-8 text \(byte 0xe9"):
        list_dataset("thingi10k", str(thingi(tmp_path, geometry=bad)))
    bad = f"{SUMMARY_HEADER}\n1,10,CC-BY\n2,11,Licence \xe0 moi\n".encode("latin-1")
    with pytest.raises(DatasetError, match=r"input_summary.csv:3: metadata is not UTF-8 text"):
        list_dataset("thingi10k", str(thingi(tmp_path / "b", summary=bad)))


@pytest.mark.parametrize("summary,msg", [
    (f"{SUMMARY_HEADER}\n1,10,CC-BY\n2\n", r"input_summary.csv:3: row has 1 field\(s\), the header has 3"),
    ("Thing ID,License\n10,CC-BY\n", r"input_summary.csv: metadata needs column\(s\) \['ID'\]"),
    (f"{SUMMARY_HEADER}\n,10,CC-BY\n", r"input_summary.csv:2: empty ID"),
])
def test_damaged_input_summary_names_file_and_line(tmp_path, summary, msg):
    with pytest.raises(DatasetError, match=msg):
        list_dataset("thingi10k", str(thingi(tmp_path, summary=summary.encode())))


def test_bom_is_accepted(tmp_path):
    root = thingi(tmp_path, summary=f"\ufeff{SUMMARY_HEADER}\n1,10,CC-BY\n".encode())
    assert list_dataset("thingi10k", str(root)).sources[0].license == "CC-BY"


@pytest.mark.parametrize("which,data,where", [
    ("geometry", f"{GEO_HEADER}\n1,8,2,1,0,1\n2,8\n".encode(), "geometry_data.csv:3:"),
    ("geometry", f"{GEO_HEADER}\n1,8,2,1,0,1\n2,8,\xff,1,0,1\n".encode("latin-1"), "geometry_data.csv:3:"),
    ("summary", f"{SUMMARY_HEADER}\n1,10,CC-BY\n2,\n".encode(), "input_summary.csv:3:"),
])
def test_damaged_thingi_metadata_is_one_cli_line(tmp_path, which, data, where):
    root = thingi(tmp_path, **{which: data})
    r = run("preprocess", "--dataset", "thingi10k", "--root", root, "--out", tmp_path / "o", "--dry-run")
    line = one_error_line(r)
    assert str(root / "metadata") in line and where in line
    assert not (tmp_path / "o").exists()


def test_real_thingi_metadata_reads_in_place(shared_data):
    meta = shared_data / "thingi10k" / "metadata"
    if not (meta / "geometry_data.csv").is_file():
        pytest.skip("no Thingi10K metadata")
    import csv

    genus, license_ = read_metadata(meta)
    for got, name in ((genus, "geometry_data.csv"), (license_, "input_summary.csv")):
        with open(meta / name, newline="") as f:
            assert len(got) == sum(1 for _ in csv.DictReader(f)) > 9000  # every row read, none refused
    assert sum(g >= 0 for g in genus.values()) > 0 and all(isinstance(g, int) for g in genus.values())


def test_folder_metadata_not_utf8_names_the_line(tmp_path):
    box(tmp_path / "x.obj")
    (tmp_path / "metadata.csv").write_bytes(b"shape_id,license\nx,ok\ny,caf\xe9\n")
    with pytest.raises(DatasetError, match=r"metadata.csv:3: metadata is not UTF-8 text"):
        list_dataset("folder", str(tmp_path))


# -- folder reader: symlinks ------------------------------------------------------------------------
def test_symlinked_category_folder_and_mesh_file_are_listed(tmp_path):
    root, elsewhere = tmp_path / "root", tmp_path / "elsewhere"
    box(root / "cups" / "a.obj")
    box(elsewhere / "chairs" / "c.obj", 1)
    box(elsewhere / "chairs" / "deep" / "d.obj", 2)
    box(elsewhere / "lone.obj", 3)
    os.symlink(elsewhere / "chairs", root / "chairs")  # os.walk without followlinks dropped it silently
    os.symlink(elsewhere / "lone.obj", root / "cups" / "lone.obj")
    lst = list_dataset("folder", str(root))
    got = {s.shape_id: (s.category, s.source_path) for s in lst.sources}
    assert got == {"chairs/c": ("chairs", str(root / "chairs" / "c.obj")),
                   "chairs/deep/d": ("chairs", str(root / "chairs" / "deep" / "d.obj")),
                   "cups/a": ("cups", str(root / "cups" / "a.obj")),
                   "cups/lone": ("cups", str(root / "cups" / "lone.obj"))}
    assert lst.broken_links == [] and lst.unreadable == []


def test_folder_reached_twice_is_listed_once_under_its_real_path(tmp_path):
    box(tmp_path / "z" / "y.obj")
    box(tmp_path / "z" / "sub" / "w.obj", 1)
    os.symlink(tmp_path / "z", tmp_path / "a_link")  # sorts before z: the real path still wins
    os.symlink(tmp_path / "z" / "sub", tmp_path / "b_sub")
    os.symlink(tmp_path / "z" / "y.obj", tmp_path / "z" / "y_again.obj")
    lst = list_dataset("folder", str(tmp_path))
    assert [s.shape_id for s in lst.sources] == ["z/sub/w", "z/y"]
    note = next(n for n in lst.notes if "already listed" in n)
    assert note.startswith("3 symlink(s)") and str(tmp_path / "a_link") in note and "y_again.obj" in note
    assert lst.broken_links == []


def test_dangling_and_cyclic_links_are_counted_not_skipped(tmp_path):
    box(tmp_path / "a" / "x.obj")
    os.symlink(tmp_path / "nowhere.obj", tmp_path / "a" / "gone.obj")
    os.symlink(tmp_path / "missing_folder", tmp_path / "lost")
    os.symlink(tmp_path / "l2", tmp_path / "l1")
    os.symlink(tmp_path / "l1", tmp_path / "l2")
    os.symlink("..", tmp_path / "a" / "up")  # a folder above itself: would list the tree again, forever
    os.symlink(".", tmp_path / "a" / "here")
    lst = list_dataset("folder", str(tmp_path))
    assert [s.shape_id for s in lst.sources] == ["a/x"]
    why = dict(lst.broken_links)
    assert sorted(why) == sorted(str(tmp_path / p) for p in ("a/gone.obj", "lost", "l1", "l2", "a/up", "a/here"))
    assert why[str(tmp_path / "a" / "gone.obj")].startswith("dangling symlink (target")
    assert why[str(tmp_path / "lost")].startswith("dangling symlink")
    assert why[str(tmp_path / "l1")] == "symlink loop"
    assert why[str(tmp_path / "a" / "up")].startswith("symlink cycle") and "a folder above it" in why[
        str(tmp_path / "a" / "here")]
    assert any(n.startswith("6 symlink(s) lead nowhere") for n in lst.notes)


def test_cycle_through_a_followed_link_ends(tmp_path):
    root, outside = tmp_path / "root", tmp_path / "outside"
    box(root / "r.obj")
    box(outside / "o.obj", 1)
    os.symlink(outside, root / "ext")
    os.symlink(root, outside / "back")  # ext/back is root again: a cycle, not a second copy
    os.symlink(outside, outside / "again")
    lst = list_dataset("folder", str(root))
    assert [s.shape_id for s in lst.sources] == ["ext/o", "r"]
    assert sorted(p for p, _ in lst.broken_links) == [str(root / "ext" / "again"), str(root / "ext" / "back")]


def test_broken_links_reach_summary_manifest_inspect_and_table(tmp_path, capsys, monkeypatch):
    root = tmp_path / "root"
    box(root / "a" / "x.obj")
    box(root / "a" / "y.obj", 1)
    os.symlink(tmp_path / "nowhere", root / "a" / "gone.obj")
    out = tmp_path / "out"
    r = run("preprocess", "--dataset", "folder", "--root", root, "--out", out, "--json", *FAST)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["broken_links"] == [[str(root / "a" / "gone.obj"),
                                        f"dangling symlink (target {tmp_path / 'nowhere'} does not exist)"]]
    assert "broken symlinks (not listed)" in r.stderr and "1 broken symlink(s) in total" in r.stderr
    man = json.loads((out / "manifest.json").read_text())
    assert man["listing"]["broken_links"] == summary["broken_links"]
    assert man["listing"]["split_overlap_models"] == 0
    assert main(["inspect", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["broken_links"] == summary["broken_links"] and rep["shapes"] == 2
    monkeypatch.setenv("COLUMNS", "240")
    assert main(["inspect", str(out)]) == 0
    assert "1 broken symlink(s) not listed: " + str(root / "a" / "gone.obj") in capsys.readouterr().out


# -- ShapeNet: models in two split lists ------------------------------------------------------------
SYN = "03001627"


def shapenet(tmp_path, lists: dict[str, list[str]], models=("a", "b", "c", "d", "e")):
    root, splits = tmp_path / "sn", tmp_path / "splits"
    for k, m in enumerate(models):
        box(root / SYN / m / "model.obj", k)
    (splits / SYN).mkdir(parents=True)
    for sp, ids in lists.items():
        (splits / SYN / f"{sp}.lst").write_text("".join(f"{i}.npz\n" for i in ids))
    return root, splits


LEAKY = {"train": ["a", "b", "c", "e", "gone1", "gone2"], "val": ["c", "d", "e", "gone1"],
         "test": ["b", "d", "e", "gone2"]}


def test_model_in_two_splits_is_counted_and_gets_the_held_out_split(tmp_path):
    root, splits = shapenet(tmp_path, LEAKY)
    lst = list_dataset("shapenet", str(root), splits=str(splits))
    assert {s.shape_id.split("/")[1]: s.split for s in lst.sources} == \
        {"a": "train", "b": "test", "c": "val", "d": "test", "e": "test"}
    # on disk only: gone1/gone2 are in two lists too but change nothing (counted once as missing)
    assert lst.split_overlap_models == 4
    assert lst.split_overlaps == {"train+test": 2, "train+val": 2, "val+test": 2}
    assert lst.split_overlap_examples == [f"{SYN}/b (train, test)", f"{SYN}/c (train, val)", f"{SYN}/d (val, test)",
                                          f"{SYN}/e (train, val, test)"]
    assert lst.missing_from_disk == {"val": 1, "test": 1}
    note = next(n for n in lst.notes if "more than one split" in n)
    assert note.startswith("4 model(s) on disk are listed in more than one split (train+test 2, train+val 2, "
                           "val+test 2); each is kept in the most held-out one (test > val > train)")
    # --split keeps what the rule assigned; the overlap is still reported
    tr = list_dataset("shapenet", str(root), splits=str(splits), split=["train"])
    assert [s.shape_id for s in tr.sources] == [f"{SYN}/a"] and tr.split_overlap_models == 4


def test_split_assignment_does_not_depend_on_list_order(tmp_path):
    a = list_dataset("shapenet", str(shapenet(tmp_path / "1", LEAKY)[0]), splits=str(tmp_path / "1" / "splits"))
    rev = {k: list(reversed(v)) for k, v in LEAKY.items()}
    b = list_dataset("shapenet", str(shapenet(tmp_path / "2", rev)[0]), splits=str(tmp_path / "2" / "splits"))
    assert [(s.shape_id, s.split) for s in a.sources] == [(s.shape_id, s.split) for s in b.sources]


def test_repeated_line_in_one_list_is_no_overlap(tmp_path):
    root, splits = shapenet(tmp_path, {"train": ["a", "a", "b"], "test": ["c"]}, models=("a", "b", "c"))
    lst = list_dataset("shapenet", str(root), splits=str(splits), strict_splits=True)
    assert lst.split_overlap_models == 0 and [s.split for s in lst.sources] == ["train", "train", "test"]


def test_strict_splits_refuses_with_one_line(tmp_path):
    root, splits = shapenet(tmp_path, LEAKY)
    with pytest.raises(DatasetError, match=r"--strict-splits: 4 model\(s\) on disk are listed in more than one "
                                           rf"split \(train\+test 2, train\+val 2, val\+test 2\), e.g. {SYN}/b"):
        list_dataset("shapenet", str(root), splits=str(splits), strict_splits=True)
    out = tmp_path / "out"
    for extra in (["--dry-run"], FAST):
        line = one_error_line(run("preprocess", "--dataset", "shapenet", "--root", root, "--splits", splits,
                                  "--out", out, "--strict-splits", *extra))
        assert "4 model(s)" in line and f"{SYN}/b (train, test)" in line
        assert not out.exists()  # refused before --out is created


def test_strict_splits_from_a_config_file_and_the_python_api(tmp_path):
    root, splits = shapenet(tmp_path, LEAKY)
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"dataset": {"strict_splits": True}}))
    line = one_error_line(run("preprocess", "--dataset", "shapenet", "--root", root, "--splits", splits,
                              "--out", tmp_path / "o", "--config", conf, "--dry-run"))
    assert "--strict-splits: 4 model(s)" in line
    raw = {"dataset": {"kind": "shapenet", "root": str(root), "splits": str(splits), "strict_splits": True},
           "stages": {"load": {}, "normalize": {}}, "runner": {"executor": "inline", "progress": False}}
    with pytest.raises(DatasetError, match="--strict-splits: 4 model"):
        run_preprocess(raw, tmp_path / "api")
    assert not (tmp_path / "api" / "manifest.json").exists()


@pytest.mark.parametrize("args,msg", [
    (["--dataset", "folder"], "needs dataset.kind shapenet, not 'folder'"),
    (["--dataset", "shapenet"], "needs dataset.splits (--splits)"),
])
def test_strict_splits_without_split_lists_is_refused(tmp_path, args, msg):
    box(tmp_path / "r" / SYN / "a" / "model.obj")
    line = one_error_line(run("preprocess", *args, "--root", tmp_path / "r", "--out", tmp_path / "o",
                              "--strict-splits", "--dry-run"))
    assert msg in line


def test_strict_splits_leaves_existing_config_hashes_alone():
    base = {"kind": "shapenet", "root": "/data/sn", "splits": "/data/splits", "categories": ["chair"]}
    plain = resolve_config({"dataset": base})
    saved = plain.to_dict(runner=False)
    # a config saved before the field existed: exactly these keys, and it resolves to the same hash
    assert sorted(saved["dataset"]) == ["categories", "category", "kind", "metadata", "root", "split", "splits"]
    assert resolve_config(saved).hash() == plain.hash()
    for v in (False, True):  # the flag only refuses, never changes the output: a resume may add or drop it
        cfg = resolve_config({"dataset": {**base, "strict_splits": v}})
        assert cfg.hash() == plain.hash() and cfg.to_dict(runner=False) == saved
        assert cfg.to_dict()["dataset"].get("strict_splits") is (True if v else None)
        assert resolve_config(cfg.to_dict()).dataset.strict_splits is v  # what the workers get back


def test_overlaps_reach_summary_manifest_inspect_and_table(tmp_path, capsys, monkeypatch):
    root, splits = shapenet(tmp_path, LEAKY)
    out = tmp_path / "out"
    r = run("preprocess", "--dataset", "shapenet", "--root", root, "--splits", splits, "--out", out, "--json",
            *FAST)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["split_overlap_models"] == 4 and s["split_overlaps"] == {"train+test": 2, "train+val": 2, "val+test": 2}
    assert f"{SYN}/b (train, test)" in s["split_overlap_examples"]
    assert "models in two splits" in r.stderr and "(--strict-splits refuses such lists)" in r.stderr
    man = json.loads((out / "manifest.json").read_text())
    assert man["listing"]["split_overlap_models"] == 4 and man["listing"]["split_overlaps"] == s["split_overlaps"]
    assert "strict_splits" not in man["config"]["dataset"]
    assert main(["inspect", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["split_overlap_models"] == 4 and rep["by_category_split"] == {"chair/test": 3, "chair/train": 1,
                                                                            "chair/val": 1}
    monkeypatch.setenv("COLUMNS", "240")
    assert main(["inspect", str(out)]) == 0
    assert "4 model(s) on disk are listed in more than one split (train+test 2" in capsys.readouterr().out


def test_real_split_lists_have_no_overlap(shared_data):
    splits = shared_data / "shapenet" / "splits"
    for syn in sorted(p.name for p in splits.iterdir() if p.is_dir()):
        member = read_split_memberships(splits, syn)
        assert member and all(len(v) == 1 and v[0] in SPLITS for v in member.values()), syn
    root = shared_data / "shapenet" / "ShapeNetCore.v2"
    lst = list_dataset("shapenet", str(root), splits=str(splits), categories=["mug"], strict_splits=True)
    assert lst.sources and lst.split_overlap_models == 0
