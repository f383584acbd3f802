"""The experiment engine: scene generators, sweeps, executors, episode records, statistics and tables.

* :mod:`~torch_mppi_cbf.experiments.fields`: seeded cluttered fields (a scenario factory);
* :mod:`~torch_mppi_cbf.experiments.grid`: what a sweep runs (scenes, controller configurations,
  episodes, grids);
* :mod:`~torch_mppi_cbf.experiments.episodes`: episodes into records, one robot or a batch of
  environments, under stopping rules (collision, deadlock);
* :mod:`~torch_mppi_cbf.experiments.engine`: tasks, the sweep, resume;
* :mod:`~torch_mppi_cbf.experiments.executors`: local worker processes, Ray;
* :mod:`~torch_mppi_cbf.experiments.records`: the episode record and its JSON-lines file;
* :mod:`~torch_mppi_cbf.experiments.stats`: rates with Wilson intervals, medians, quartiles;
* :mod:`~torch_mppi_cbf.experiments.tables`: Markdown tables and the marked sections they go into.
* :mod:`~torch_mppi_cbf.experiments.op_count`: the tensor operations a piece of code issues, by part (the
  benchmark scripts that count them).

Experiment code only: the controllers never import this package.
"""

from .engine import Sweep as Sweep, SweepResult as SweepResult, plan_tasks as plan_tasks, run_sweep as run_sweep
from .episodes import Rules as Rules, run_batch as run_batch, run_single as run_single
from .executors import LocalExecutor as LocalExecutor, RayExecutor as RayExecutor, make_executor as make_executor
from .fields import FieldSpec as FieldSpec, cluttered_field as cluttered_field, export_fields as export_fields
from .grid import (
    PLANT as PLANT,
    ControllerConfig as ControllerConfig,
    Episode as Episode,
    Grid as Grid,
    Keep as Keep,
    Scene as Scene,
    Setup as Setup,
    cases as cases,
    field_cases as field_cases,
)
from .records import EpisodeRecord as EpisodeRecord, load_records as load_records
from .stats import Rate as Rate, summarize as summarize, wilson_interval as wilson_interval
