"""The operation counter the counting scripts share (``torch_mppi_cbf/experiments/op_count.py``)."""

from __future__ import annotations

import torch

from torch_mppi_cbf.experiments.op_count import OperationCounter


def test_counts_a_plain_sequence_exactly_by_label():
    """Its counts of a plain sequence of operations are exact (the reference: the sequence written out here),
    attributed to the innermost label, the default label where none claims them; outside, nothing is counted."""
    x = torch.ones(3)
    counter = OperationCounter("rest")
    with counter:
        y = (x + 1.0) * x
        y.sum()
    assert counter.counts == {"rest": 3} and counter.total == 3
    counter = OperationCounter("other")
    with counter:
        (x * 2.0).sum()
        with counter.label("stage"):
            x - 1.0
            with counter.label("inner"):
                x.neg()
            x.abs()
    (x + 5.0).sum()
    assert counter.counts == {"other": 2, "stage": 2, "inner": 1} and counter.total == 5
    assert counter.stack == ["other"]
