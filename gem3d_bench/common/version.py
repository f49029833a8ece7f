"""The toolkit's version (one place; ``gem3d_bench.__version__`` re-exports it) and the versions of the
libraries every provenance record names."""
from __future__ import annotations

import platform

__version__ = "0.1.0"


def core_versions() -> dict[str, str]:
    """Versions recorded with every output: the toolkit, Python, numpy (torch where it is imported)."""
    import sys

    import numpy

    out = {"gem3d_bench": __version__, "python": platform.python_version(), "numpy": numpy.__version__}
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch"] = torch.__version__
    return out
