"""`gem3d-bench demo` (what `make demo` runs): the embedded default end to end, no ../shared needed.

It runs from a wheel of the package installed into a fresh venv (not from the source tree), so the test also
shows that the wheel holds everything the commands need (published tables, presets, the viewer).
"""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory):
    """(venv python, wheel path): the wheel built from this checkout, installed alone in a new venv whose only
    other path is this environment's site-packages (for the dependencies: nothing is downloaded)."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"  # a copy of what the build reads: no build/ folder of the checkout can leak into it
    shutil.copytree(REPO / "gem3d_bench", src / "gem3d_bench", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                        "--no-index", "-q", "-w", str(root / "dist")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (wheel,) = (root / "dist").glob("gem3d_bench-*.whl")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
                        "-q", str(wheel)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # the dependencies from this environment; its .pth files (the editable install of the checkout) are not
    # read from an added path, so `gem3d_bench` can only come from the wheel
    (site / "zz_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return py, wheel


def _clean_env() -> dict:
    """The environment without PYTHONPATH: nothing but the venv decides where gem3d_bench comes from."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def test_wheel_holds_the_package_and_its_version(wheel_venv, tmp_path):
    py, wheel = wheel_venv
    names = zipfile.ZipFile(wheel).namelist()
    assert "gem3d_bench/reports/published/gem3d.csv" in names and "gem3d_bench/cli/demo.py" in names
    assert not any(n.startswith(("tests/", "bench/")) for n in names)
    r = subprocess.run([str(py.parent / "gem3d-bench"), "--version"], capture_output=True, text=True, cwd=tmp_path,
                       env=_clean_env())
    version = wheel.name.split("-")[1]
    assert r.returncode == 0 and r.stdout.strip() == f"gem3d-bench {version}", r.stdout + r.stderr
    r = subprocess.run([str(py), "-c", "import gem3d_bench; print(gem3d_bench.__file__)"], capture_output=True,
                       text=True, cwd=tmp_path, check=True, env=_clean_env())
    assert str(py.parent.parent) in r.stdout and str(REPO) not in r.stdout  # the wheel's copy, not the checkout


@pytest.mark.slow  # about 3 min on 2 cores (the whole demo from the wheel): CI runs it (CI=true)
def test_demo_end_to_end(wheel_venv, tmp_path):
    py, _ = wheel_venv
    out = tmp_path / "demo"
    env = _clean_env()
    r = subprocess.run([str(py.parent / "gem3d-bench"), "demo", "--out", str(out), "--workers", "2", "--json"],
                       capture_output=True, text=True, timeout=1200, cwd=tmp_path, env=env)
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
