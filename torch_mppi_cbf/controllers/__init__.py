"""Sampling-based controllers of the paper: MPPI (Sec. IV-A), shielded MPPI (Sec. IV-B), MPPI-CBF (Sec. IV-C); and
MPPI over per-sample CBF-filtered rollouts (Guaranteed-Safe MPPI style)."""

from .base import (
    CONDITIONS as CONDITIONS,
    DEFAULT_ALPHA as DEFAULT_ALPHA,
    DEFAULT_GAMMA as DEFAULT_GAMMA,
    DEFAULT_LAMBDA as DEFAULT_LAMBDA,
    Diagnostics as Diagnostics,
    SamplingController as SamplingController,
)
from .filtered import FilteredMPPI as FilteredMPPI
from .mppi import MPPI as MPPI
from .mppi_cbf import MPPICBF as MPPICBF
from .shielded import ShieldedMPPI as ShieldedMPPI, project_halfspaces as project_halfspaces
