#!/usr/bin/env python
"""``python scripts/bench_clutter.py`` runs ``torch-mppi-cbf bench clutter`` (:mod:`torch_mppi_cbf.app.bench_clutter`,
its options and outputs) with this repository as the root of ``--update-docs``. The module's names are
importable from here."""

import os
import sys

from torch_mppi_cbf.app import bench_clutter as _app

globals().update({k: v for k, v in vars(_app).items() if not k.startswith("__")})
__doc__ = _app.__doc__
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    """:func:`torch_mppi_cbf.app.bench_clutter.main` with the repository as the ``--update-docs`` root."""
    return _app.main(argv, prog="python scripts/bench_clutter.py", defaults={"docs": ROOT})


if __name__ == "__main__":
    sys.exit(main())
