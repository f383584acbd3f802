#!/usr/bin/env python
"""Write the scenario file's JSON Schema, ``torch_mppi_cbf/sim/scenario.schema.json``, from the code's definitions.

    python scripts/write_scenario_schema.py          # report whether the file is stale (exit 1 if it is)
    python scripts/write_scenario_schema.py --write  # rewrite it

The schema is :func:`torch_mppi_cbf.sim.schema.scenario_schema` (the Scenario fields, obstacle records, models
and the controller options of ``OPTIONS``); ``tests/test_scenario_schema.py`` fails while the file differs
from it: run this after changing any of them.
"""

from __future__ import annotations

import argparse
import sys

from torch_mppi_cbf.sim.schema import SCHEMA_PATH, schema_text, write_schema


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the file (default: report only)")
    args = parser.parse_args(argv)
    if args.write:
        print(f"{'wrote' if write_schema() else 'unchanged'} {SCHEMA_PATH}")
        return 0
    stale = not SCHEMA_PATH.exists() or SCHEMA_PATH.read_text(encoding="utf-8") != schema_text()
    print(f"{SCHEMA_PATH}: {'stale, run with --write' if stale else 'up to date'}")
    return int(stale)


if __name__ == "__main__":
    sys.exit(main())
