"""The README's walkthrough ("From raw ShapeNet to the paper's tables") runs as written, on the shared fixtures.

Every command of the block after ``<!-- walkthrough -->`` runs in order in a scratch folder; the only changes
are the ones that keep CI short, appended to the README's own arguments (fewer training steps, a coarser
meshing grid, 2 workers) and listed in ``SMALL_DATA``. A command that fails, or an output a later command
needs that is not there, fails the test with the command line.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = (REPO / ".." / "shared").resolve()

# (sub-command prefix) → extra arguments for small data; everything else is the README's
SMALL_DATA = {
    ("preprocess",): ["--workers", "2"],
    ("train",): ["--set", "train.steps=12", "--set", "train.log_every=4"],
    # the tiny preset's own 300 autoencoder steps: enough for the test mug's envelope to have an inside, so the
    # reconstruct → score recon → report chain runs on a real mesh (measured on the fixtures, released rules:
    # empty at step 100, the whole mug, 175k vertices, at 200 and at 300; the test checks it below)
    ("train", "autoencoder"): ["--set", "train.steps=300"],
    # CPU-sized decoding, as `gem3d-bench demo` does: a 96³ grid and 250 bound directions (2.6× less CPU time
    # than the default 128³ and 1000 on the mug; bound_radii over 1000 directions was most of it)
    ("reconstruct",): ["--resolution", "96", "--bound-dirs", "250"],
    # the walkthrough is checked for running end to end, not for the tiny model's quality
    ("score", "recon"): ["--min-coverage", "0"],
    ("sample",): ["--resolution", "48", "--skeleton-steps", "4", "--latent-steps", "4"],
    ("report",): ["--quiet"],
}


def walkthrough_commands(readme: str) -> list[list[str]]:
    """The commands of the README's walkthrough block, continuation lines joined, comments dropped."""
    m = re.search(r"<!-- walkthrough -->\s*```bash\n(.*?)```", readme, re.S)
    assert m, "README.md has no <!-- walkthrough --> bash block"
    text = m.group(1).replace("\\\n", " ")
    cmds = [shlex.split(line) for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert all(c[0] == "gem3d-bench" for c in cmds), [c[0] for c in cmds]
    return [c[1:] for c in cmds]


def test_the_walkthrough_block_is_found_and_covers_every_step():
    cmds = walkthrough_commands((REPO / "README.md").read_text())
    subs = [" ".join(c[:2]) if c[0] in ("train", "score") else c[0] for c in cmds]
    for needed in ("preprocess", "inspect", "train autoencoder", "train skeleton", "train latent", "reconstruct",
                   "sample", "score recon", "score gen", "report"):
        assert needed in subs, needed


@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "data" / "shapenet").is_dir(), reason="needs ../shared/data/shapenet")
def test_readme_walkthrough_runs_on_the_fixtures(tmp_path):
    cmds = walkthrough_commands((REPO / "README.md").read_text())
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    for args in cmds:
        args = [a.replace("../shared", str(SHARED)) for a in args]
        for prefix, extra in SMALL_DATA.items():
            if tuple(args[:len(prefix)]) == prefix:
                args = args + extra
        r = subprocess.run([sys.executable, "-m", "gem3d_bench", *args], cwd=tmp_path, capture_output=True,
                           text=True, timeout=1500, env=env)
        assert r.returncode == 0, f"gem3d-bench {' '.join(args)}\n{r.stderr[-3000:]}"
        if args[0] == "reconstruct":  # the recon chain below needs the test mug's mesh
            rec = json.loads((tmp_path / "runs/recon/reconstruct.json").read_text())
            assert rec["written"] == rec["shapes"] == 1 and not rec["failures"], rec
    # what the chain made: a dataset, three runs, meshes, two results and two reports
    m = json.loads((tmp_path / "data/sn/manifest.json").read_text())
    assert m["status"] == "complete" and m["counts"]["shapes"] >= 17
    assert (tmp_path / "runs/recon/reconstruct.json").is_file() and list((tmp_path / "runs/gen/chair").glob("*.ply"))
    assert (tmp_path / "results/recon.parquet").is_file() and (tmp_path / "results/gen_chair.json").is_file()
    for rep in ("reports/recon", "reports/gen"):
        assert list((tmp_path / rep).glob("*.md")), rep
