#!/usr/bin/env python
"""Write the ``Args`` sections of the controllers' docstrings from the options table.

    python scripts/write_option_docs.py          # report the classes whose source docstrings are stale (exit 1)
    python scripts/write_option_docs.py --write  # rewrite them in the source files

The controllers' options are declared once, in :data:`torch_mppi_cbf.controllers.options.OPTIONS`; each
controller's docstring carries the ``Args`` section :func:`~torch_mppi_cbf.controllers.options.args_section`
makes from it, written into the source so that ``help()`` and an IDE show the same text.
``tests/test_options.py`` fails while a source docstring differs from the table: run this after editing
``OPTIONS`` or ``ARGUMENTS``.
"""

from __future__ import annotations

import argparse
import sys

from torch_mppi_cbf.controllers.options import controller_classes, source_docstring, with_args_section, write_docstrings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the source files (default: report only)")
    args = parser.parse_args(argv)
    if args.write:
        for path in write_docstrings():
            print(f"wrote {path}")
        return 0
    stale = [cls.__name__ for cls in controller_classes() if with_args_section(source_docstring(cls), cls) != source_docstring(cls)]
    if stale:
        print("stale Args sections: " + ", ".join(stale) + " (run with --write)")
        return 1
    print("the Args sections match the options table")
    return 0


if __name__ == "__main__":
    sys.exit(main())
