#!/usr/bin/env python
"""``python scripts/tune.py`` runs ``torch-mppi-cbf tune`` (:mod:`torch_mppi_cbf.app.tune`, its options and outputs)
with this repository's BENCHMARKS.md as the page of ``--bench-step``. The module's names are importable from
here."""

import os
import sys

from torch_mppi_cbf.app import tune as _app

globals().update({k: v for k, v in vars(_app).items() if not k.startswith("__")})
__doc__ = _app.__doc__
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    """:func:`torch_mppi_cbf.app.tune.main` writing ``--bench-step`` into the repository's BENCHMARKS.md."""
    return _app.main(argv, prog="python scripts/tune.py", defaults={"bench_output": os.path.join(ROOT, "BENCHMARKS.md")})


if __name__ == "__main__":
    main()
