"""Metrics: reconstruction (per shape) and generation (per set).

Batching convention everywhere: padded ``(B, N, 3)`` point sets with optional
``lengths (B,)``, or unbatched ``(N, 3)``; results are float64 numpy arrays.
"""
from .registry import MetricInfo, all_metrics, lookup  # noqa: F401

# --- reconstruction metrics (issue #4) --- BEGIN RECON
# --- reconstruction metrics (issue #4) --- END RECON

# --- generative metrics (issue #5) --- BEGIN GEN
# --- generative metrics (issue #5) --- END GEN
