"""Sampling-based controllers of the paper: MPPI (Sec. IV-A), shielded MPPI (Sec. IV-B), MPPI-CBF (Sec. IV-C); and
MPPI over per-sample CBF-filtered rollouts (Guaranteed-Safe MPPI style)."""

from .base import CONDITIONS as CONDITIONS, SamplingController as SamplingController
from .diagnostics import Diagnostics as Diagnostics
from .filtered import FilteredMPPI as FilteredMPPI
from .mppi import MPPI as MPPI
from .mppi_cbf import MPPICBF as MPPICBF
from .options import DEFAULT_ALPHA as DEFAULT_ALPHA, DEFAULT_ALPHA_DT as DEFAULT_ALPHA_DT
from .options import DEFAULT_GAMMA as DEFAULT_GAMMA, DEFAULT_LAMBDA as DEFAULT_LAMBDA
from .shielded import ShieldedMPPI as ShieldedMPPI, project_halfspaces as project_halfspaces
