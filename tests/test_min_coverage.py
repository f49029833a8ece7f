"""``ShapeDataset(min_coverage=...)`` (``data.min_coverage``, issue 21): shapes below a visibility coverage are skipped."""
from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from gem3d_bench.errors import UserError
from gem3d_bench.model.data import ShapeDataset


def _coverage(data: ShapeDataset) -> dict:
    t = pq.read_table(data._files, columns=["shape_id", "split", "visibility_coverage"]).to_pydict()
    return {s: c for s, sp, c in zip(t["shape_id"], t["split"], t["visibility_coverage"]) if sp == "train"}


def _lowered(src, dst, factor: float = 0.9):
    """A copy of the dataset with every shape's visibility_coverage scaled by a different amount (the fixture's
    are all 1.0): shape j of a shard gets ``factor ** (j + 1)``."""
    import shutil

    import pyarrow as pa

    shutil.copytree(src, dst)
    for f in sorted(dst.rglob("*.parquet")):
        t = pq.read_table(f)
        if "visibility_coverage" not in t.column_names:
            continue
        cov = pa.array([factor ** (j + 1) for j in range(t.num_rows)], type=pa.float64())
        t = t.set_column(t.column_names.index("visibility_coverage"), t.schema.field("visibility_coverage"), cov)
        pq.write_table(t, f)
    return dst


def test_min_coverage_skips_the_shapes_below_it(model_dataset, tmp_path):
    every = ShapeDataset(_lowered(model_dataset, tmp_path / "d"), "skeleton", split="train", num_medial=64)
    cov = _coverage(every)
    assert sorted(cov) == sorted(every.shape_ids) and every.skipped_low_coverage == 0
    values = sorted(set(cov.values()))
    assert len(values) >= 2, cov  # the fixture's shapes differ in coverage
    cut = (values[0] + values[1]) / 2  # between the worst shape and the next
    some = ShapeDataset(tmp_path / "d", "skeleton", split="train", num_medial=64, min_coverage=cut)
    assert sorted(some.shape_ids) == sorted(s for s, c in cov.items() if c >= cut)
    assert some.skipped_low_coverage == sum(c < cut for c in cov.values()) >= 1
    assert len(some) == len(every) - some.skipped_low_coverage


def test_min_coverage_is_checked(model_dataset):
    for bad in (1.5, -0.1, "high", True):
        with pytest.raises(UserError, match=r"min_coverage must be a number in \[0, 1\], got "):
            ShapeDataset(model_dataset, "skeleton", split="train", num_medial=64, min_coverage=bad)


def test_inspect_lists_the_worst_shapes_by_quality(model_dataset, tmp_path):
    from gem3d_bench.cli.inspect_cmd import dataset_report

    rep = dataset_report(str(_lowered(model_dataset, tmp_path / "d")))
    worst = rep["worst_quality"]
    assert 1 <= len(worst) <= 10
    cov = [w["visibility_coverage"] for w in worst]
    assert cov == sorted(cov) and cov[0] < 1.0  # lowest coverage first
    assert all(0.0 <= w["medial_envelope_miss"] <= 1.0 for w in worst)  # the medial stage's ceiling estimate


def test_data_min_coverage_from_the_run_config_reaches_the_dataset(model_dataset, tmp_path):
    from gem3d_bench.model.runconfig import open_data, resolve_run_config

    lowered = _lowered(model_dataset, tmp_path / "d")
    every = ShapeDataset(lowered, "skeleton", split="train", num_medial=64)
    values = sorted(set(_coverage(every).values()))
    cut = (values[0] + values[1]) / 2
    spec = resolve_run_config("skeleton", "tiny", [f"data.min_coverage={cut}"])
    assert spec.data.min_coverage == cut
    _, _, data = open_data(spec, lowered)
    assert data.min_coverage == cut and data.skipped_low_coverage >= 1
    assert len(data) == len(every) - data.skipped_low_coverage
