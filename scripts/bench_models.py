#!/usr/bin/env python
"""``python scripts/bench_models.py`` runs ``torch-mppi-cbf bench models`` (:mod:`torch_mppi_cbf.app.bench_models`,
its options and outputs) with this repository's docs/models.md as the page of ``--update-docs`` and
runs/models as the default output. The module's names are importable from here."""

import os
import sys

from torch_mppi_cbf.app import bench_models as _app

globals().update({k: v for k, v in vars(_app).items() if not k.startswith("__")})
__doc__ = _app.__doc__
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    """:func:`torch_mppi_cbf.app.bench_models.main` with the repository's page and output folder."""
    return _app.main(argv, prog="python scripts/bench_models.py",
                     defaults={"docs": os.path.join(ROOT, "docs", "models.md"), "out": os.path.join(ROOT, "runs", "models")})


if __name__ == "__main__":
    sys.exit(main())
