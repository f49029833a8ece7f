"""Readers on the real fixtures: synsets, names, splits, Thingi10K genus and licenses."""
import collections

import pytest

from gem3d_bench.datasets import list_dataset, resolve_category
from gem3d_bench.datasets.base import DatasetError
from gem3d_bench.datasets.synsets import LARGEST_10, SYNSETS
from gem3d_bench.datasets.thingi10k import genus_from_metadata


def test_synset_table():
    assert len(SYNSETS) == 55
    assert resolve_category("chair") == ("03001627", "chair")
    assert resolve_category("04379243") == ("04379243", "table")
    assert resolve_category("Vessel") == ("04530566", "watercraft")
    assert all(resolve_category(n)[1] == n for n in LARGEST_10)
    with pytest.raises(ValueError, match="unknown ShapeNet category 'chiar'"):
        resolve_category("chiar")


def test_split_lists_cover_all_55(shared_data):
    assert sorted(p.name for p in (shared_data / "shapenet/splits").iterdir()) == sorted(SYNSETS)


def test_shapenet_fixtures(shared_data):
    root = shared_data / "shapenet/ShapeNetCore.v2"
    lst = list_dataset("shapenet", str(root), splits=str(shared_data / "shapenet/splits"))
    assert len(lst.sources) == 41
    by_syn = collections.Counter(s.synset for s in lst.sources)
    assert by_syn == {"02691156": 4, "02828884": 8, "03001627": 11, "04090263": 4, "02958343": 1,
                      "02808440": 6, "03797390": 7}
    for s in lst.sources:
        assert s.category == SYNSETS[s.synset]
        assert s.shape_id == f"{s.synset}/{s.source_path.split('/')[-3]}"
    # every fixture's split agrees with the lists on disk
    for s in lst.sources:
        mid = s.shape_id.split("/")[1]
        found = [sp for sp in ("train", "val", "test")
                 if f"{mid}.npz" in (shared_data / f"shapenet/splits/{s.synset}/{sp}.lst").read_text().split()]
        assert s.split == (found[0] if found else None)
    assert sum(lst.missing_from_disk.values()) > 0  # the lists name far more models than are on disk


def test_shapenet_filters(shared_data):
    root = str(shared_data / "shapenet/ShapeNetCore.v2")
    lst = list_dataset("shapenet", root, splits=str(shared_data / "shapenet/splits"),
                       categories=["chair", "02828884"], split=["train", "test"])
    assert {s.category for s in lst.sources} == {"chair", "bench"}
    assert all(s.split in ("train", "test") for s in lst.sources)
    with pytest.raises(DatasetError, match="unknown ShapeNet category"):
        list_dataset("shapenet", root, categories=["nope"])
    with pytest.raises(DatasetError, match="no shapes found"):
        list_dataset("shapenet", root, categories=["table"])


def test_shapenet_v1_layout(tmp_path):
    d = tmp_path / "03001627" / "abc"
    d.mkdir(parents=True)
    (d / "model.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    lst = list_dataset("shapenet", str(tmp_path))
    assert [s.shape_id for s in lst.sources] == ["03001627/abc"] and lst.sources[0].split is None
    assert "v1" in lst.notes[-1]


def test_thingi10k_fixtures(shared_data):
    lst = list_dataset("thingi10k", str(shared_data / "thingi10k"))
    assert len(lst.sources) == 128
    g = collections.Counter(s.source_genus for s in lst.sources)
    assert g[0] == 27 and g[1] == 4 and g[12] == 1 and g[-1] == 128 - 32
    assert all(s.license for s in lst.sources)


def test_thingi_genus_rule():
    row = dict(euler_characteristic="-22", num_connected_components="1", num_boundary_edges="0",
               vertex_manifold="1")
    assert genus_from_metadata(row) == 12
    assert genus_from_metadata({**row, "num_connected_components": "2"}) == -1
    assert genus_from_metadata({**row, "num_boundary_edges": "3"}) == -1
    assert genus_from_metadata({**row, "euler_characteristic": "-3"}) == -1


def test_folder_reader(tmp_path):
    (tmp_path / "cups").mkdir()
    (tmp_path / "cups" / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "top.stl").write_text("x")
    (tmp_path / "top.obj").write_text("x")
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "metadata.csv").write_text("shape_id,genus,split\ncups/a,3,test\n")
    lst = list_dataset("folder", str(tmp_path))
    ids = {s.shape_id: s for s in lst.sources}
    assert set(ids) == {"cups/a", "top.stl", "top.obj"}
    assert ids["cups/a"].category == "cups" and ids["cups/a"].source_genus == 3 and ids["cups/a"].split == "test"
    assert ids["top.stl"].category == tmp_path.name and ids["top.obj"].source_genus == -1
    lst = list_dataset("folder", str(tmp_path), category="mine")
    assert {s.category for s in lst.sources} == {"mine"}


def test_missing_root_and_empty(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        list_dataset("folder", str(tmp_path / "nope"))
    with pytest.raises(DatasetError, match="no shapes found"):
        list_dataset("folder", str(tmp_path))
