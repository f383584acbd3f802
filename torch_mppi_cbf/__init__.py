"""torch_mppi_cbf: MPPI-CBF (safe sampling-based control) in PyTorch."""

from .safe_distribution import (
    SafeDistribution as SafeDistribution,
    SafeDistributionLayer as SafeDistributionLayer,
    Status as Status,
    chance_constant as chance_constant,
    solve_safe_distribution as solve_safe_distribution,
)

__version__ = "0.1.0"
