"""The failures table's ``retryable`` rule: which ``error_type`` values depend on the run, not the shape."""
from __future__ import annotations

# error_type values (failures.error_type) of the run's limits: over --timeout, over --max-memory-mb, a
# crashed or killed worker; ``--retry-failed`` re-runs these, every other failure is the shape's
RETRYABLE_TYPES = frozenset({"Timeout", "MemoryLimit", "WorkerCrash"})


def is_retryable(error_type: str) -> bool:
    """Whether a failure of this ``error_type`` is worth re-running."""
    return error_type in RETRYABLE_TYPES
