"""`gem3d-bench demo` (what `make demo` runs): the embedded default end to end, no ../shared needed."""
import json
import subprocess
from pathlib import Path

import pandas as pd

from pipeline_helpers import cli


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run(cli("demo", "--out", out, "--workers", "2", "--json"), capture_output=True, text=True,
                       timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)
    assert res["summary"]["ok"] == 13 and not res["failures"]
    assert res["genus_known"] == 13 and res["genus_kept"] >= 12  # procedural shapes of known genus
    for row in res["shapes"]:
        assert row["is_watertight"] and row["medial_num_full"] >= 2048
    scores = pd.read_parquet(res["results"])
    assert (scores.status == "ok").all() and scores.chamfer_3ds2vs.notna().all()
    assert (scores.iou > 0.8).all()  # the watertight solid hugs the input solid
    html = Path(res["report"]["html"]).read_text()
    assert "<table" in html and "data:image/png;base64" in html
    assert "genus kept on" in r.stderr and "report.html" in r.stderr
    # the terminal summary fits 100 columns (tables as metric blocks); the files keep the wide table
    tables = [ln for ln in r.stderr.splitlines() if ln[:1] in "|┃│┏┡└━┌"]
    assert len(tables) > 20 and max(map(len, tables)) <= 100, max(tables, key=len)
    assert "CD (3DS2VS) ×10² ↓ · GEM3D-tiny" in Path(res["report"]["md"]).read_text()
