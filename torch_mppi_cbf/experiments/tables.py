"""Markdown tables of sweep statistics, and the marked sections of README / docs pages they go into."""

from __future__ import annotations

import os
import platform
import re
from typing import Any, Iterable, Sequence

__all__ = ["markdown_table", "parse_markdown_tables", "num", "braces", "rate_cell", "steps_cell", "replace_section",
           "read_section_bounds"]


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub Markdown table.

    Raises:
        ValueError: a row whose length differs from the header's.

    Example:
        >>> print(markdown_table(["a", "b"], [["1", "2"]]))
        | a | b |
        |---|---|
        | 1 | 2 |
    """
    for i, row in enumerate(rows):
        if len(row) != len(header):
            raise ValueError(f"rows[{i}]: expected {len(header)} cells, got {len(row)}")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def parse_markdown_tables(text: str) -> list[list[list[str]]]:
    """The Markdown tables of ``text`` as lists of rows of stripped cells (header first, separators dropped).

    Example:
        >>> parse_markdown_tables(chr(10).join(["x", "| a | b |", "|---|---|", "| 1 | 2 |"]))
        [[['a', 'b'], ['1', '2']]]
    """
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            if not re.fullmatch(r"\|(---\|)+", line.strip()):
                current.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def braces(values: Iterable[float]) -> str:
    """``{10, 0.5}``: numbers in braces, ``:g`` formatted."""
    return "{" + ", ".join(f"{v:g}" for v in values) + "}"


def num(x: float | None, fmt: str = ".2f") -> str:
    """``format(x, fmt)``, ``"-"`` for ``None``."""
    return "-" if x is None else format(x, fmt)


def rate_cell(stat: dict[str, Any], *, interval: bool = True) -> str:
    """``"0.95 [0.76, 0.99] 19/20"`` from a rate of :func:`~torch_mppi_cbf.experiments.stats.summarize`
    (``{"rate", "count", "n", "ci95"}``); without ``interval`` just ``"0.95"``."""
    if not interval:
        return f"{stat['rate']:.2f}"
    lo, hi = stat["ci95"]
    return f"{stat['rate']:.2f} [{lo:.2f}, {hi:.2f}] {stat['count']}/{stat['n']}"


def steps_cell(s: dict[str, Any]) -> str:
    """``"45 [44, 46.25]"``: median [IQR] of the steps of successful episodes, ``"-"`` if none."""
    if s["steps_median"] is None:
        return "-"
    return f"{s['steps_median']:g} [{s['steps_q1']:g}, {s['steps_q3']:g}]"


def read_section_bounds(path: str | os.PathLike[str], start: str, end: str, *, name: str = "--readme") -> tuple[str, str]:
    """``path``'s text before the marker ``start`` and after the marker ``end``.

    Raises:
        ValueError: naming ``name``, if ``path`` cannot be read or lacks exactly one ordered pair of markers.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            old = fh.read()
    except OSError as exc:
        raise ValueError(f"{name}: cannot read {path!r} ({exc.strerror})") from None
    starts, ends = old.count(start), old.count(end)
    if starts != 1 or ends != 1 or old.index(start) > old.index(end):
        raise ValueError(f"{name}: expected {path!r} to contain one {start!r} followed by one "
                         f"{end!r}, got {starts} start and {ends} end marker(s)")
    head, rest = old.split(start)
    return head, rest.split(end)[1]


def replace_section(path: str | os.PathLike[str], start: str, end: str, text: str, *, name: str = "--readme") -> None:
    """Replace what lies between the markers ``start`` and ``end`` in ``path`` by ``text`` (nothing else
    of the file changes).

    Raises:
        ValueError: as :func:`read_section_bounds`.
    """
    head, tail = read_section_bounds(path, start, end, name=name)
    with open(os.fspath(path), "w", encoding="utf-8") as fh:
        fh.write(head + start + "\n" + text.rstrip("\n") + "\n" + end + tail)


def write_section(path: str | os.PathLike[str], start: str, end: str, text: str, *, title: str = "# Benchmarks") -> None:
    """Put ``text`` between the markers ``start`` and ``end`` in ``path``: replaced where the markers are,
    appended as a new section where they are not (the file is created with ``title`` if missing). What the
    benchmark scripts use for their sections of ``BENCHMARKS.md`` and the docs pages."""
    path = os.fspath(path)
    old = open(path, encoding="utf-8").read() if os.path.exists(path) else title + "\n"
    section = f"{start}\n{text.rstrip(chr(10))}\n{end}"
    if start in old and end in old:
        head, rest = old.split(start, 1)
        new = head + section + rest.split(end, 1)[1]
    else:
        new = old.rstrip("\n") + "\n\n" + section + "\n"
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(new)


def machine_line(minutes: float) -> str:
    """The provenance sentence of a benchmark section: the run's minutes, the machine, its load at the end and
    the versions (torch imported here only when this is called)."""
    import torch

    return (f"{minutes:.1f} min on {platform.machine()} ({platform.system()}), {os.cpu_count()} cores shared with other "
            f"users (1-minute load average {os.getloadavg()[0]:.1f} at the end), torch {torch.__version__}, Python "
            f"{platform.python_version()}.")  # fmt: skip


def benchmark_section(title: str, table: str, caption: str, script: str, argv: Sequence[str] | None) -> str:
    """A benchmark script's section of ``BENCHMARKS.md``: ``## title``, the table, the caption (what was measured,
    with :func:`machine_line`) and the command that reproduces it (``python scripts/<script> <argv>``; ``argv``
    None: this process's arguments)."""
    import shlex
    import sys

    command = shlex.join(["python", f"scripts/{script}", *(argv if argv is not None else sys.argv[1:])])
    return "\n".join([f"## {title}", "", table, "", caption, "", f"Command: `{command}`"])


def publish(text: str, start: str, end: str, *, write: bool, path: str | os.PathLike[str] = "BENCHMARKS.md") -> None:
    """Print a benchmark section and, with ``write``, put it between its markers in ``path`` (:func:`write_section`)."""
    print(text)
    if write:
        write_section(path, start, end, text)
