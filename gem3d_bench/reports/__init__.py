"""Report tables comparing methods: per category (GEM3D Tables 1-2, supplement) and by genus (Table 3).

``load`` reads result files, ``tables`` builds a format-independent :class:`Table`, ``formats``
renders Markdown/CSV/LaTeX/JSON, ``html`` one self-contained HTML page with plots and a gallery,
``build.make_report`` does all of it for the ``report`` command.
"""
from gem3d_bench.reports.load import GenResults, ReconResults, load_many, load_results, select_metrics
from gem3d_bench.reports.tables import (MEAN_10, MEAN_ALL, TEN_LARGEST, MetricSpec, Row, Table, align_recon,
                                        build_tables, canonical_category, category_table, gen_category_table,
                                        genus_table)

__all__ = ["GenResults", "ReconResults", "load_many", "load_results", "select_metrics", "MEAN_10", "MEAN_ALL",
           "TEN_LARGEST", "MetricSpec", "Row", "Table", "align_recon", "build_tables", "canonical_category",
           "category_table", "gen_category_table", "genus_table", "make_report"]


def make_report(*args, **kwargs):
    """See :func:`gem3d_bench.reports.build.make_report`."""
    from gem3d_bench.reports.build import make_report as _mk

    return _mk(*args, **kwargs)
