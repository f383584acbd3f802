"""torch_mppi_cbf: MPPI-CBF (safe sampling-based control) in PyTorch.

The public API: the safe-distribution program (:func:`solve_safe_distribution`,
:class:`SafeDistributionLayer`), the building blocks (dynamics, barriers and obstacle shapes, the CBF condition rows, costs,
the executed :class:`Plant`), the three controllers of the paper (:class:`MPPI`, :class:`ShieldedMPPI`,
:class:`MPPICBF`), MPPI over CBF-filtered rollouts (:class:`FilteredMPPI`), and the scenario runner used by the command line ``torch-mppi-cbf``.
"""

from .cbf.barriers import Barrier as Barrier, BarrierUnion as BarrierUnion, CircleObstacles as CircleObstacles
from .cbf.footprint import BodyBarrier as BodyBarrier, Footprint as Footprint
from .cbf.conditions import CONDITIONS as CONDITIONS, Rows as Rows, cbf_rows as cbf_rows
from .controllers import (
    MPPI as MPPI,
    MPPICBF as MPPICBF,
    Diagnostics as Diagnostics,
    FilteredMPPI as FilteredMPPI,
    ShieldedMPPI as ShieldedMPPI,
)
from .cost_to_go import DistanceField as DistanceField
from .costs import CollisionPenalty as CollisionPenalty, GoalCost as GoalCost
from .dynamics import (
    ControlAffineDynamics as ControlAffineDynamics,
    DoubleIntegrator2D as DoubleIntegrator2D,
    DynamicUnicycle as DynamicUnicycle,
    FunctionDynamics as FunctionDynamics,
    KinematicBicycle as KinematicBicycle,
    SingleIntegrator2D as SingleIntegrator2D,
    Unicycle as Unicycle,
)
from .sim.plant import Plant as Plant
from .cbf.projection import min_norm_correction as min_norm_correction, project_halfspaces as project_halfspaces
from .sim.runner import EpisodeResult as EpisodeResult, build_controller as build_controller, run_episode as run_episode
from .solver.safe_distribution import (
    SafeDistribution as SafeDistribution,
    SafeDistributionLayer as SafeDistributionLayer,
    Status as Status,
    chance_constant as chance_constant,
    solve_safe_distribution as solve_safe_distribution,
)
from .sim.scenarios import Scenario as Scenario
from .cbf.shapes import (
    BoxObstacles as BoxObstacles,
    EllipseObstacles as EllipseObstacles,
    PlanarShapes as PlanarShapes,
    Walls as Walls,
)
from .cbf.stopping import StoppingDistance as StoppingDistance

__version__ = "0.1.0"
