"""gem3d-bench: preprocessing, metrics and reports for 3D generative modelling (GEM3D and friends)."""
from .common.version import __version__


def open_dataset(path):
    """Open a preprocessed dataset; see :class:`gem3d_bench.store.reader.Dataset`."""
    from .store.reader import open_dataset as _open

    return _open(path)


__all__ = ["open_dataset", "__version__"]
