"""Cached constant tensors of the native solver's stages (candidate tables, index ranges, cone masks).

The native solver runs in inference mode when no derivative is wanted (:mod:`.native`), but a cache
outlives the call: a constant first built there would be an inference tensor, which later autograd code
cannot save for backward. :func:`constant_cache` builds them with inference mode off.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["constant_cache"]


def constant_cache(maxsize: int):
    """``functools.lru_cache(maxsize)`` for a builder of constant tensors, run with inference mode off."""

    def wrap(fn):
        @functools.lru_cache(maxsize=maxsize)
        @functools.wraps(fn)
        def build(*args):
            with torch.inference_mode(False):
                return fn(*args)

        return build

    return wrap
