"""The controllers' options: defaults, validators, the action limits and the disturbance factor, the memory budget.

:class:`MemoryBudget` is the part of :class:`~torch_mppi_cbf.controllers.base.SamplingController` that sizes a
control step (:meth:`MemoryBudget.memory_estimate`) against the memory the device has (:func:`available_memory`)
and refuses, at construction and on the first call, a step that cannot fit.
"""

from __future__ import annotations

import math
import os

import torch

__all__ = ["DEFAULT_ALPHA", "DEFAULT_GAMMA", "DEFAULT_LAMBDA", "MemoryBudget", "available_memory"]

# Chosen by measurement with scripts/tune_alpha.py (table in the project report / BENCHMARKS.md).
DEFAULT_ALPHA = 5.0
DEFAULT_LAMBDA = 1.0
DEFAULT_GAMMA = 0.3


def available_memory(device: torch.device | str = "cpu") -> int | None:
    """Bytes available for new tensors on ``device``: ``MemAvailable`` of ``/proc/meminfo`` (else
    ``os.sysconf`` free pages) for the CPU, free plus cached-unused memory for CUDA; ``None`` if unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device))
    if device.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive_int(name: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return value


def _choice(name: str, value, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name}: must be one of {set(choices)}, got {value!r}")
    return value


def _limits(u_min, u_max, m: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``(m,)`` lower and upper limits (``-inf`` / ``inf`` where absent), validated."""
    out = []
    for name, value, fill in (("u_min", u_min, -math.inf), ("u_max", u_max, math.inf)):
        if value is None:
            out.append(torch.full((m,), fill, dtype=dtype))
            continue
        try:
            t = torch.as_tensor(value, dtype=dtype)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name}: expected {m} numbers (+-inf allowed), got {value!r}") from err
        if t.dim() == 0:
            t = t.expand(m)
        if t.shape != (m,):
            raise ValueError(f"{name}: expected shape ({m},) (one limit per control channel), got {tuple(t.shape)}")
        if bool(torch.isnan(t).any()) or bool((t == -fill).any()):
            raise ValueError(f"{name}: expected numbers or {fill} (no limit), got {t.tolist()}")
        out.append(t.clone())
    lo, hi = out
    if bool((lo > hi).any()):
        raise ValueError(f"u_min, u_max: expected u_min <= u_max per channel, got {lo.tolist()} and {hi.tolist()}")
    return lo, hi


def _disturbance_factor(value, m: int, dtype: torch.dtype) -> torch.Tensor | None:
    """``(m, m)`` factor ``L`` of the disturbance ``w = L eps`` from ``(m,)`` standard deviations or ``(m, m)``."""
    if value is None:
        return None
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"disturbance_sigma: expected ({m},) standard deviations or an ({m}, {m}) factor, got {value!r}") from err
    if t.dim() == 0:
        t = t.expand(m)
    if t.shape == (m,):
        if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
            raise ValueError(f"disturbance_sigma: expected finite standard deviations >= 0, got {t.tolist()}")
        return torch.diag(t)
    if t.shape != (m, m):
        raise ValueError(f"disturbance_sigma: expected shape ({m},) or ({m}, {m}), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("disturbance_sigma: expected finite values, got NaN or inf")
    return t.clone()



class MemoryBudget:
    """The memory budget of a control step (a mixin of :class:`~torch_mppi_cbf.controllers.base.SamplingController`)."""

    _step_workspace: int = 32
    """Temporaries of one horizon step alive at once, in units of a sample's per-step data
    ``J (m + 1) + m^2 + n + m`` (:meth:`memory_estimate`; calibrated against the peaks that
    ``scripts/bench_controllers.py`` measures)."""

    def memory_estimate(self, num_envs: int = 1, dtype: torch.dtype | None = None) -> int:
        """Bytes one control step needs (without autograd): what the rollout keeps for the update law and
        :attr:`last` (draws ``eps`` and perturbations ``(E, K, T, m)``, states ``(E, K, T+1, n)``, status and
        slack ``(E, K, T, J)`` where solved) plus one horizon step's temporaries (``_step_workspace`` times a
        sample's per-step data). With gradients (``alpha``, ``c`` learned) every step's temporaries are
        kept for the backward pass: about ``T`` times the second part.

        Args:
            num_envs: ``E``.
            dtype: default the module's.
        """
        E, K, T = num_envs, self.num_samples, self.horizon
        n, m, J = self.state_dim, self.control_dim, self.num_constraints
        size = (dtype or self.noise_sigma.dtype).itemsize
        kept = E * K * (2 * T * m + (T + 1) * n) * size
        if self._reports:
            kept += E * K * T * (8 + J * size)
        return kept + E * K * self._step_workspace * (J * (m + 1) + m * m + n + m) * size

    def _check_memory(self, num_envs: int, device: torch.device, dtype: torch.dtype) -> None:
        need, free = self.memory_estimate(num_envs, dtype), available_memory(device)
        if free is not None and need > free:
            gib = 2.0**30
            raise ValueError(
                f"num_samples, horizon: K={self.num_samples}, T={self.horizon} with E={num_envs} environment(s) "
                f"(n={self.state_dim}, m={self.control_dim}, J={self.num_constraints}, {dtype}) need about "
                f"{need / gib:.3g} GiB per control step, more than the {free / gib:.3g} GiB available on {device}; "
                "reduce num_samples, horizon or num_envs"
            )
