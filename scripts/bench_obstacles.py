#!/usr/bin/env python
"""``python scripts/bench_obstacles.py`` runs ``torch-mppi-cbf bench obstacles``
(:mod:`torch_mppi_cbf.app.bench_obstacles`, its options and outputs) with this repository's docs/obstacles.md as
the default ``--output`` (``--no-write``: print only). The module's names are importable from here."""

import os
import sys

from torch_mppi_cbf.app import bench_obstacles as _app

globals().update({k: v for k, v in vars(_app).items() if not k.startswith("__")})
__doc__ = _app.__doc__
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> str:
    """:func:`torch_mppi_cbf.app.bench_obstacles.main` writing into the repository's docs/obstacles.md."""
    return _app.main(argv, prog="python scripts/bench_obstacles.py",
                     defaults={"output": os.path.join(ROOT, "docs", "obstacles.md")})


if __name__ == "__main__":
    main()
