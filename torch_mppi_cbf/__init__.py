"""torch_mppi_cbf: MPPI-CBF (safe sampling-based control) in PyTorch.

The public API: the safe-distribution program (:func:`solve_safe_distribution`,
:class:`SafeDistributionLayer`), the building blocks (dynamics, barriers, costs), the three controllers of
the paper (:class:`MPPI`, :class:`ShieldedMPPI`, :class:`MPPICBF`), and the scenario runner used by the
command line ``torch-mppi-cbf``.
"""

from .barriers import Barrier as Barrier, CircleObstacles as CircleObstacles
from .controllers import (
    MPPI as MPPI,
    MPPICBF as MPPICBF,
    Diagnostics as Diagnostics,
    ShieldedMPPI as ShieldedMPPI,
)
from .costs import CollisionPenalty as CollisionPenalty, GoalCost as GoalCost
from .dynamics import (
    ControlAffineDynamics as ControlAffineDynamics,
    SingleIntegrator2D as SingleIntegrator2D,
    Unicycle as Unicycle,
)
from .runner import EpisodeResult as EpisodeResult, build_controller as build_controller, run_episode as run_episode
from .safe_distribution import (
    SafeDistribution as SafeDistribution,
    SafeDistributionLayer as SafeDistributionLayer,
    Status as Status,
    chance_constant as chance_constant,
    solve_safe_distribution as solve_safe_distribution,
)
from .scenarios import Scenario as Scenario

__version__ = "0.1.0"
