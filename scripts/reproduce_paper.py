#!/usr/bin/env python
"""``python scripts/reproduce_paper.py`` runs ``torch-mppi-cbf reproduce`` (:mod:`torch_mppi_cbf.app.reproduce`,
its options and outputs) with this repository's README.md and docs/results.md as the files of
``--update-readme``. The module's names are importable from here."""

import os
import sys

from torch_mppi_cbf.app import reproduce as _app

globals().update({k: v for k, v in vars(_app).items() if not k.startswith("__")})
__doc__ = _app.__doc__
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    """:func:`torch_mppi_cbf.app.reproduce.main` with the repository's files as the ``--update-readme`` targets."""
    return _app.main(argv, prog="python scripts/reproduce_paper.py",
                     defaults={"readme": os.path.join(ROOT, "README.md"),
                               "results": os.path.join(ROOT, "docs", "results.md")})


if __name__ == "__main__":
    sys.exit(main())
