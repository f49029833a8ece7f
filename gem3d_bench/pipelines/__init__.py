"""Preprocessing pipeline: stages, config, runner, executors."""
from __future__ import annotations


def run_preprocess(config, out, **kwargs):
    """Run (or resume) a preprocessing run; see :func:`gem3d_bench.pipelines.runner.run_preprocess`."""
    from .runner import run_preprocess as _run

    return _run(config, out, **kwargs)
