"""Fixtures shared by several test modules."""

from __future__ import annotations

import contextlib

import pytest
import torch
from helpers import one_torch_thread


@pytest.fixture
def one_thread():
    """One torch thread: a control step is many tiny ops, which two threads on a loaded machine slow ~10x."""
    with one_torch_thread():
        yield


@pytest.fixture
def no_compile(monkeypatch):
    """``torch.compile`` as the identity: the compiled code path, run eagerly."""
    monkeypatch.setattr(torch, "compile", lambda fn, **_: fn)


@pytest.fixture
def forbid_sync(monkeypatch):
    """A context manager under which every data-dependent host synchronisation (``bool(tensor)``,
    ``.item()``, ``nonzero()``, ``tolist()``, ``int()``, ``float()``) raises an ``AssertionError``: what a
    horizon loop must not do for ``torch.compile(fullgraph=True)`` and CUDA graphs."""

    def sync(*_, **__):
        raise AssertionError("host synchronisation in the horizon loop")

    @contextlib.contextmanager
    def forbidden():
        with monkeypatch.context() as mp:
            for name in ("__bool__", "item", "nonzero", "tolist", "__int__", "__float__"):
                mp.setattr(torch.Tensor, name, sync)
            mp.setattr(torch, "nonzero", sync)
            yield

    return forbidden
