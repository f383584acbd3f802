r"""Autograd inside the horizon loop, which may run in inference mode.

A control call without gradients runs the controllers' horizon loop under ``torch.inference_mode()``
(:mod:`torch_mppi_cbf.controllers.base`, "Inference mode"), where autograd is off whatever
``torch.enable_grad()`` says. The library's own Jacobians by autograd (a barrier given only as ``h(x, t)``, a
model given only by its step, the high-order CBF of a barrier without analytic terms) run in a
:func:`local_grad` block, inference mode off and gradients on, on inputs made :func:`ordinary`: a tensor made
in inference mode can neither be saved for a backward pass nor be given ``requires_grad`` outside it.
"""

from __future__ import annotations

import contextlib
import types
from collections.abc import Iterator

import torch

__all__ = ["library_code", "local_grad", "ordinary"]

PACKAGE = __name__.split(".")[0]


@contextlib.contextmanager
def local_grad() -> Iterator[None]:
    """Inference mode off and gradients on, for a local autograd computation (module docstring)."""
    with torch.inference_mode(False), torch.enable_grad():
        yield


def library_code(obj) -> bool:
    """``obj`` (a module, a function or a bound method) is this package's own code: its class, or the function and
    the class of the object it is bound to, defined in the package (a lambda or a subclass written elsewhere is
    not). The controllers' loop runs in inference mode only over the package's own code
    (:mod:`torch_mppi_cbf.controllers.base`, "Inference mode")."""
    if isinstance(obj, types.MethodType):
        names = (obj.__func__.__module__, type(obj.__self__).__module__)
    elif isinstance(obj, types.FunctionType):
        names = (obj.__module__,)
    else:
        names = (type(obj).__module__,)
    return all(n == PACKAGE or n.startswith(PACKAGE + ".") for n in names)


def ordinary(t):
    """``t`` itself, or a copy where it is a tensor made in inference mode (module docstring); anything that is
    not a tensor as it is."""
    return t.clone() if isinstance(t, torch.Tensor) and t.is_inference() else t
