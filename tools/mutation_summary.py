"""Per-module summary of a mutmut run (``make mutants``; docs/mutation.md): not a test.

Reads mutmut's result files ``mutants/**/*.py.meta`` and prints, per mutated module, the mutants generated,
killed, survived, timed out and not run (no covering test, or not reached by a partial run), then the
surviving mutants' names (``mutmut show NAME`` prints one's diff).

Usage: ``python tools/mutation_summary.py [--survivors]`` from the repository root.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

COLUMNS = ("killed", "survived", "timeout", "no tests", "not checked")


def summarize(root: Path = Path("mutants")) -> tuple[dict[str, Counter], list[str]]:
    """``{module: Counter(status)}`` and the surviving mutants' names."""
    from mutmut.stats import status_by_exit_code  # the dev extra's mutmut: imported only when run

    table, survivors = {}, []
    for meta in sorted(root.rglob("*.py.meta")):
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        if not codes:
            continue
        module = str(meta.relative_to(root))[: -len(".meta")]
        counts = Counter(status_by_exit_code[c] for c in codes.values())
        table[module] = counts
        survivors += sorted(k for k, c in codes.items() if status_by_exit_code[c] == "survived")
    return table, survivors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--survivors", action="store_true", help="also list the surviving mutants")
    args = parser.parse_args()
    table, survivors = summarize()
    print("| module | generated | " + " | ".join(COLUMNS) + " | killed / run |")
    print("|---" * (len(COLUMNS) + 3) + "|")
    total = Counter()
    for module, counts in table.items():
        total += counts
        run = counts["killed"] + counts["survived"] + counts["timeout"]
        rate = f"{counts['killed'] / run:.1%}" if run else "-"
        print(f"| `{module}` | {sum(counts.values())} | " + " | ".join(str(counts[c]) for c in COLUMNS) + f" | {rate} |")
    run = total["killed"] + total["survived"] + total["timeout"]
    rate = f"{total['killed'] / run:.1%}" if run else "-"
    print(f"| all | {sum(total.values())} | " + " | ".join(str(total[c]) for c in COLUMNS) + f" | {rate} |")
    if args.survivors:
        print("\nsurvivors:")
        for name in survivors:
            print(" ", name)


if __name__ == "__main__":
    main()
