"""Command line: ``torch-mppi-cbf run`` runs one configuration over a range of seeds; ``reproduce``, ``bench``,
``compare`` and ``tune`` run the experiments (:data:`SUBCOMMANDS`, docs/cli.md).

Example::

    torch-mppi-cbf run --scenario single --controller mppi-cbf --samples 200 --horizon 20 \\
        --seeds 0:3 --out runs/demo

writes

* ``OUT/metrics.json``::

      {"config": {...},
       "records": [{"seed", "reached", "collided", "steps", "min_barrier",
                    "safe_sample_fraction", "ms_per_step"}, ...],
       "summary": {"success_rate", "collision_rate", "median_steps",
                   "mean_safe_sample_fraction", "median_ms_per_step",
                   "episodes", "successes", "collisions", "success_ci95", "collision_ci95"}}

  (see :func:`summarize` for the statistics; non-finite numbers are written as ``null``),
* ``OUT/trajectories.png`` (executed trajectories, one per seed) and ``OUT/costs.png`` (running cost),
* with ``--gif``, ``OUT/episode_<seed>.gif`` (the episode animated, every second state, moving obstacles
  included),
* a TensorBoard run per seed under ``OUT/tb/<seed>`` (:mod:`torch_mppi_cbf.app.tb`).

A scenario file's ``"controller"`` object sets controller options; the flags given override it
(:func:`_controller_options`; ``config`` records the condition, its source and reason, every option with its
source, and in ``params`` the gains the controller was built with: ``alpha``, ``c``, ``lambda_``, ...).
``run --print-schema`` prints the scenario file's JSON Schema (:mod:`torch_mppi_cbf.sim.schema`).

``main(argv)`` returns the exit code: 0 on success, 2 for a usage error (argparse's message) or an
invalid value (``error: ...`` on stderr, no traceback, naming the flag: a controller's or scenario's error about
an argument names the flag that set it, :data:`FLAGS`). A controller flag with a value other than its default
that ``--controller`` does not use (``--backend cvxpylayers`` with ``--controller mppi``) is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
from typing import Any, Sequence

import torch

from .. import __version__
from ..cbf.conditions import CONDITIONS
from ..dynamics import MODELS
from ..experiments import stats
from ..experiments.episodes import controller_params
from ..sim.runner import CONTROLLERS, EpisodeResult, build_controller, run_episode
from ..sim.scenarios import BUILTIN_SCENARIOS, GOAL_DISTANCES, Scenario

__all__ = ["main", "parse_seeds", "record_of", "summarize", "build_parser", "read_gains", "SUBCOMMANDS", "BENCHMARKS"]

RECORD_KEYS = ("seed", "reached", "collided", "steps", "min_barrier", "safe_sample_fraction", "ms_per_step")
SUMMARY_KEYS = ("success_rate", "collision_rate", "median_steps", "mean_safe_sample_fraction", "median_ms_per_step",
                "episodes", "successes", "collisions", "success_ci95", "collision_ci95")


FLAGS = {"num_samples": "--samples", "samples": "--samples", "horizon": "--horizon", "lambda_": "--lambda",
         "delta": "--delta", "alpha": "--alpha", "alpha2": "--alpha2", "c": "--c", "form": "--form",
         "backend": "--backend", "condition": "--condition", "gap": "--gap", "dynamics": "--dynamics",
         "target_ess": "--target-ess"}
"""The controller and scenario arguments the flags of ``run`` set: an error naming the argument names the flag."""

OPTION_DEFAULTS = {"backend": "native", "form": "gaussian", "alpha": None, "alpha2": None, "condition": "continuous",
                   "c": None, "delta": None, "lambda_": None, "target_ess": None}
"""The controller options ``run`` has a flag for (the ``args`` attribute is the option's name), with the options'
defaults (``None``: the controller's). A flag left out leaves the option to the scenario file's ``controller``
object, then to this default (the condition's: what the model needs, :func:`~torch_mppi_cbf.cbf.conditions.condition_for`)."""


def flag_error(err: ValueError, names: dict[str, str] | None = None) -> ValueError:
    """``err`` with its leading argument names (``"alpha: ..."``, ``"alpha2, condition: ..."``) replaced by what the
    user wrote for them: ``names`` (an option's flag or its scenario field ``controller.<name>``), else the flags
    (:data:`FLAGS`), where every name has one; else ``err`` itself."""
    names = {**FLAGS, **(names or {})}
    head, sep, rest = str(err).partition(": ")
    parts = [n.strip() for n in head.split(",")]
    if not sep or not all(n in names for n in parts):
        return err
    return ValueError(", ".join(names[n] for n in parts) + ": " + rest)


def _check_used(args: argparse.Namespace) -> None:
    """A ``ValueError`` naming the flag and ``--controller`` for a controller flag given a value other than its
    default that the chosen controller does not use (its option's ``used_by``, :data:`~torch_mppi_cbf.controllers.options.OPTIONS`)."""
    from ..controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
    from ..controllers.options import OPTIONS

    classes = {"mppi": MPPI, "shield": ShieldedMPPI, "mppi-cbf": MPPICBF, "filtered": FilteredMPPI}
    for name, default in OPTION_DEFAULTS.items():
        opt = OPTIONS[name]
        if getattr(args, name) in (None, default) or opt.used_by_class(classes[args.controller]):
            continue
        users = " / ".join(sorted(k for k, cls in classes.items() if opt.used_by_class(cls)))
        flag = FLAGS[name]
        raise ValueError(f"{flag}: --controller {args.controller} does not use it (it applies to --controller {users}); "
                         f"drop {flag} or choose one of those controllers")


class _PrintSchema(argparse.Action):
    """``run --print-schema``: print the scenario file's JSON Schema (the package's file) and exit 0."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        from ..sim.schema import SCHEMA_PATH

        sys.stdout.write(SCHEMA_PATH.read_text(encoding="utf-8"))
        parser.exit(0)


def parse_seeds(text: str) -> range:
    """``"A:B"`` -> ``range(A, B)``: the seeds ``A .. B-1`` (integers, ``0 <= A < B``).

    Raises:
        ValueError: naming ``--seeds`` for anything else.
    """
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--seeds: expected A:B with integers 0 <= A < B (seeds A..B-1), got {text!r}") from None
    if a < 0 or b <= a:
        raise ValueError(f"--seeds: expected A:B with 0 <= A < B (seeds A..B-1), got {text!r}")
    return range(a, b)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def record_of(seed: int, result: EpisodeResult) -> dict[str, Any]:
    """The ``metrics.json`` record of one episode.

    ``min_barrier`` is ``min_t min_j h_j(x_t)`` over the executed states, ``safe_sample_fraction`` the
    mean over steps of the controller's safe-sample fraction, ``ms_per_step`` the mean wall-clock time
    of a control call; ``None`` where undefined (no step executed, or not reported).
    """
    return {
        "seed": int(seed),
        "reached": bool(result.reached),
        "collided": bool(result.collided),
        "steps": int(result.steps),
        "min_barrier": _finite_or_none(result.min_barrier_overall),
        "safe_sample_fraction": _finite_or_none(result.mean_safe_fraction),
        "ms_per_step": _finite_or_none(result.ms_per_step),
    }


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Summary statistics over episode records (:func:`record_of`), from :mod:`torch_mppi_cbf.experiments.stats`.

    * ``success_rate``: fraction of episodes that reached the goal and did not collide.
    * ``collision_rate``: fraction of episodes that collided.
    * ``median_steps``: median ``steps`` over the *successful* episodes only; ``None`` if none
      succeeded (a failed episode's length is the step limit, not a time to goal).
    * ``mean_safe_sample_fraction``: mean over episodes of their ``safe_sample_fraction`` (those
      that report one; ``None`` if none does).
    * ``median_ms_per_step``: median over episodes of ``ms_per_step`` (``None`` if none).
    * ``episodes``, ``successes``, ``collisions``: the counts behind the rates, and ``success_ci95``,
      ``collision_ci95``: their Wilson 95 % intervals ``[low, high]``.

    Medians of an even count are the mean of the two middle values.

    Raises:
        ValueError: for an empty ``records``.
    """
    if not records:
        raise ValueError("records: expected at least one episode record, got none")
    n = len(records)
    success = [r for r in records if r["reached"] and not r["collided"]]
    ok, hit = stats.rate(len(success), n), stats.rate(sum(bool(r["collided"]) for r in records), n)
    return {
        "success_rate": ok.value,
        "collision_rate": hit.value,
        "median_steps": stats.median(r["steps"] for r in success),
        "mean_safe_sample_fraction": stats.mean(r["safe_sample_fraction"] for r in records),
        "median_ms_per_step": stats.median(r["ms_per_step"] for r in records),
        "episodes": n,
        "successes": ok.count,
        "collisions": hit.count,
        "success_ci95": [ok.low, ok.high],
        "collision_ci95": [hit.low, hit.high],
    }


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (``run`` subcommand)."""
    parser = argparse.ArgumentParser(prog="torch-mppi-cbf", description="MPPI-CBF experiments (paper Sec. V).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one controller configuration over a range of seeds",
                         description="Run one controller configuration over a range of seeds. A scenario file's "
                         "'controller' object sets controller options (docs/scenarios.md); the flags override it.")
    run.add_argument("--scenario", required=True,
                     help=f"built-in {'/'.join(BUILTIN_SCENARIOS)} or a scenario .json file")
    run.add_argument("--controller", required=True, choices=CONTROLLERS)
    run.add_argument("--samples", required=True, type=int, help="number of samples K")
    run.add_argument("--horizon", required=True, type=int, help="horizon T (steps)")
    run.add_argument("--seeds", required=True, help="A:B runs seeds A..B-1")
    run.add_argument("--print-schema", action=_PrintSchema,
                     help="print the JSON Schema of a scenario file (docs/scenarios.md) and exit")
    run.add_argument("--form", default=None, choices=("gaussian", "paper"),
                     help="chance-constraint form of the safe-distribution program (default: the scenario's "
                     "controller.form, else gaussian)")
    run.add_argument("--backend", default=None, choices=("native", "cvxpylayers"),
                     help="solver of the safe-distribution program (--controller mppi-cbf only; default: the "
                     "scenario's controller.backend, else native)")
    run.add_argument("--alpha", type=float, default=None, help="CBF gain (default: the controller's)")
    run.add_argument("--c", type=float, default=None, dest="c",
                     help="trust-region constant c of the safe-distribution program (default: Phi^-1(1 - delta))")
    run.add_argument("--delta", type=float, default=None,
                     help="violation probability delta in (0, 0.5), giving the default c (default: the controller's)")
    run.add_argument("--lambda", type=_temperature, default=None, dest="lambda_", metavar="LAMBDA",
                     help="temperature lambda > 0 of the MPPI update law, or 'auto' (chosen per call for the "
                          "effective sample size --target-ess x K; default: the controller's)")
    run.add_argument("--target-ess", type=float, default=None, dest="target_ess", metavar="SHARE",
                     help="with --lambda auto: the effective sample size aimed at, as a share of K in (0, 1] "
                          "(default 0.1)")
    run.add_argument("--condition", default=None, choices=CONDITIONS,
                     help="CBF condition: the paper's continuous one, discrete, or hocbf (relative degree two); "
                     "default: the scenario's controller.condition, else what the model's relative degree needs "
                     "(hocbf for double-integrator, dynamic-unicycle and a bicycle with speed_state)")
    run.add_argument("--alpha2", type=float, default=None, help="second gain of --condition hocbf (default: alpha)")
    run.add_argument("--dynamics", default=None, choices=sorted(MODELS),
                     help="robot model (overrides the scenario's; the start keeps its position and heading)")
    run.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the scenario's)")
    run.add_argument("--gap", type=float, default=None, help="surface gap of the narrow scenario (default 0.2)")
    run.add_argument("--disturbance", type=float, default=None, metavar="SIGMA",
                     help="std of the Gaussian disturbance on each applied control channel (overrides the "
                     "scenario's 'disturbance'; 0 = deterministic plant)")
    run.add_argument("--goal-distance", default=None, choices=GOAL_DISTANCES,
                     help="the running cost's distance to the goal (overrides the scenario's 'goal_distance': "
                     "the paper's straight line, or the shortest way round the static obstacles)")
    run.add_argument("--dtype", default=None, choices=("float32", "float64"), help="controller dtype")
    run.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: a control step is many small tensor ops, which extra threads "
        "slow down, e.g. 26 vs 166 ms per step at K=200 on a loaded 2-core machine; 0 keeps torch's default)",
    )
    run.add_argument("--plot-samples-at", type=int, default=None, metavar="STEP",
                     help="also plot the sample rollouts of control step STEP (OUT/samples_<seed>.png)")
    run.add_argument("--gif", action="store_true", help="also write each episode as an animation (every second state), OUT/episode_<seed>.gif")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--gains", default=None, metavar="FILE",
                     help="tuned gains of --controller mppi-cbf (alpha and c, or the learned gain): the gains.json "
                     "that `torch-mppi-cbf tune` writes")
    run.add_argument("--out", required=True, help="output directory")
    _add_experiment_parsers(sub)
    return parser


SUBCOMMANDS = {
    "reproduce": ("torch_mppi_cbf.app.reproduce", "the paper's tables and figures (Sec. V); --quick: a reduced sweep"),
    "bench": (None, "the benchmark grids: bench clutter | obstacles | models | highway"),
    "compare": ("torch_mppi_cbf.app.compare", "controllers side by side on scenes of your choice, over seeds"),
    "tune": ("torch_mppi_cbf.app.tune", "learn alpha and c (or a gain network) by gradient; writes gains.json for run --gains"),
}
"""The experiment subcommands: ``name -> (module, help)``; each module's ``main(argv, prog=...)`` parses the rest of
the command line (``torch-mppi-cbf NAME --help``). Imported when the subcommand runs."""

BENCHMARKS = {
    "clutter": ("torch_mppi_cbf.app.bench_clutter", "every controller on random cluttered fields (--quick, --export)"),
    "obstacles": ("torch_mppi_cbf.app.bench_obstacles", "the controllers on the built-in obstacle scenes (--quick)"),
    "models": ("torch_mppi_cbf.app.bench_models", "robot models under the high-order CBF (--quick)"),
    "highway": ("torch_mppi_cbf.app.highway", "driving in highway-env traffic, the cars as live obstacles (extra [sim])"),
}
"""The benchmarks of ``torch-mppi-cbf bench NAME``: ``name -> (module, help)``."""


def _add_experiment_parsers(sub) -> None:
    """The experiment subcommands in ``torch-mppi-cbf --help`` (:func:`main` hands their arguments to the module)."""
    for name, (_, text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=text, add_help=False)
        p.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def _experiment(argv: list[str]) -> int:
    """Run the experiment subcommand ``argv[0]`` with ``argv[1:]``; its exit code (0 where its main returns a
    result instead of a code; 2 for an invalid value, ``error: ...`` on stderr)."""
    import importlib

    name, rest = argv[0], argv[1:]
    prog = f"torch-mppi-cbf {name}"
    module = SUBCOMMANDS[name][0]
    if name == "bench":
        p = argparse.ArgumentParser(prog=prog, description="The benchmark grids (torch-mppi-cbf bench NAME --help).")
        p.add_argument("benchmark", choices=BENCHMARKS,
                       help="; ".join(f"{k}: {v[1]}" for k, v in BENCHMARKS.items()))
        p.add_argument("args", nargs=argparse.REMAINDER, help="the benchmark's options")
        try:
            ns = p.parse_args(rest[:1])
        except SystemExit as exc:
            return int(exc.code) if isinstance(exc.code, int) else 2
        module, prog, rest = BENCHMARKS[ns.benchmark][0], f"{prog} {ns.benchmark}", rest[1:]
    try:
        result = importlib.import_module(module).main(rest, prog=prog)
    except SystemExit as exc:  # argparse's message is printed
        return int(exc.code) if isinstance(exc.code, int) else 2
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return result if isinstance(result, int) else 0


GAINS_KIND = "torch_mppi_cbf.gains"


def _temperature(text: str):
    """``--lambda``: a number, or ``auto``."""
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0 or 'auto', got {text!r}") from None


def read_gains(path: str) -> dict[str, Any]:
    """The controller options of a gains file (:func:`torch_mppi_cbf.app.tune.gains_file`): ``{"alpha": A, "c": C}``,
    ``alpha`` a :class:`~torch_mppi_cbf.tuning.ClassKNet` with its saved weights for a learned gain.

    Raises:
        ValueError: naming ``--gains``, for a file that cannot be read, is not such a JSON object, or has an
            ``alpha`` or ``c`` that is not a finite number > 0 (or a learned gain whose weights do not load).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except OSError as err:
        raise ValueError(f"--gains: cannot read {path!r} ({err.strerror or err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"--gains: {path!r} is not JSON ({err})") from None
    if not isinstance(data, dict) or data.get("kind") != GAINS_KIND:
        raise ValueError(f"--gains: expected the gains.json of `torch-mppi-cbf tune` (a JSON object with "
                         f"\"kind\": \"{GAINS_KIND}\"), got {path!r}")

    def positive(key: str) -> float:
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"--gains: {key!r} in {path!r}: expected a finite number > 0, got {v!r}")
        return float(v)

    out: dict[str, Any] = {"c": positive("c")}
    if data.get("gain", "scalar") == "scalar":
        out["alpha"] = positive("alpha")
        return out
    mlp = data.get("mlp")
    if data.get("gain") != "mlp" or not isinstance(mlp, dict) or not isinstance(mlp.get("state"), str):
        raise ValueError(f"--gains: 'gain' in {path!r}: expected \"scalar\" with 'alpha', or \"mlp\" with "
                         f"'mlp': {{'hidden', 'h_scale', 'state'}}, got {data.get('gain')!r}")
    from ..tuning import ClassKNet

    state_path = os.path.join(os.path.dirname(os.path.abspath(path)), mlp["state"])
    try:
        net = ClassKNet(hidden=mlp.get("hidden", 16), h_scale=mlp.get("h_scale", 0.5))
        net.load_state_dict(torch.load(state_path, weights_only=True))
    except (OSError, RuntimeError, ValueError) as err:
        raise ValueError(f"--gains: the learned gain's weights {state_path!r} do not load: {err}") from None
    out["alpha"] = net
    return out


def _gain_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options ``--gains`` sets (none without it).

    Raises:
        ValueError: naming ``--gains``: a controller other than mppi-cbf, ``--alpha`` or ``--c`` given as well,
            or a bad file (:func:`read_gains`).
    """
    if args.gains is None:
        return {}
    if args.controller != "mppi-cbf":
        raise ValueError(f"--gains: tuned gains are MPPI-CBF's (alpha and c); --controller {args.controller} does "
                         "not take them: choose --controller mppi-cbf or drop --gains")
    given = [flag for flag, v in (("--alpha", args.alpha), ("--c", args.c)) if v is not None]
    if given:
        raise ValueError(f"--gains, {', '.join(given)}: --gains sets alpha and c; give one or the other")
    return read_gains(args.gains)


def _scenario(args: argparse.Namespace) -> Scenario:
    if args.scenario == "narrow":
        scenario = Scenario.builtin("narrow", **({} if args.gap is None else {"gap": args.gap}))
    elif args.gap is not None:
        raise ValueError(f"--gap: only applies to --scenario narrow, got --scenario {args.scenario!r}")
    elif args.scenario in BUILTIN_SCENARIOS:
        scenario = Scenario.builtin(args.scenario)
    elif not args.scenario.endswith(".json"):
        raise ValueError(f"--scenario: must be one of {sorted(BUILTIN_SCENARIOS)} or a .json path, got {args.scenario!r}")
    else:
        scenario = Scenario.from_json(args.scenario)
    if args.dynamics is not None and args.dynamics != scenario.model[0]:
        scenario = scenario.with_dynamics(args.dynamics)  # limits are per model: the file's do not carry over
    if args.disturbance is not None:
        if not (math.isfinite(args.disturbance) and args.disturbance >= 0):
            raise ValueError(f"--disturbance: expected a finite number >= 0, got {args.disturbance}")
        scenario = dataclasses.replace(scenario, disturbance=args.disturbance)
    if args.goal_distance is not None and args.goal_distance != scenario.goal_distance[0]:
        scenario = dataclasses.replace(scenario, goal_distance=args.goal_distance)
    return scenario


def _controller_options(args: argparse.Namespace, scenario: Scenario) -> tuple[dict[str, Any], dict[str, str], dict[str, Any]]:
    """The options ``run`` builds the controller with, what the user wrote for each, and the record of the choice.

    The scenario's ``controller`` object, then the flags given (they override it); options the controller class
    does not take are left out (``ignored``). The condition, where neither gives it, is what the model's relative
    degree needs (:func:`~torch_mppi_cbf.cbf.conditions.condition_for`). Returns ``(options, names, record)``:
    ``names`` maps an option to its flag (``--alpha``) or scenario field (``controller.alpha``), for messages;
    ``record`` holds ``condition``, ``condition_source`` (the flag, the field or ``"default"``),
    ``condition_reason``, ``options`` (option: ``{"value", "source"}``) and ``ignored`` (the scenario's options
    the controller does not take).

    Raises:
        ValueError: naming the flag or the field, for a condition the model's relative degree does not allow
            or ``alpha2`` without the condition ``hocbf``.
    """
    from ..cbf.conditions import RELATIVE_DEGREE, condition_for
    from ..controllers import MPPI, MPPICBF, FilteredMPPI, ShieldedMPPI
    from ..controllers.options import OPTIONS

    cls = {"mppi": MPPI, "shield": ShieldedMPPI, "mppi-cbf": MPPICBF, "filtered": FilteredMPPI}[args.controller]
    options: dict[str, Any] = {}
    names: dict[str, str] = {}
    sources: dict[str, str] = {}
    ignored = []
    for name, value in scenario.to_dict()["controller"].items():  # JSON values: lists, not tuples
        if not OPTIONS[name].accepted_by(cls):
            ignored.append(name)
            continue
        options[name] = value
        names[name], sources[name] = f"scenario field 'controller.{name}'", "scenario"
    for name in OPTION_DEFAULTS:
        if getattr(args, name) is not None:
            options[name], names[name], sources[name] = getattr(args, name), FLAGS[name], "flag"
    dynamics = scenario.dynamics()
    if "condition" in options:
        reason = f"given by {names['condition']}"
        source = names["condition"]
    else:
        options["condition"], reason = condition_for(dynamics)
        source = sources["condition"] = "default"
        names["condition"] = f"--condition (not given: {options['condition']!r}, the default for {scenario.model[0]})"
    condition = options["condition"]
    if not OPTIONS["condition"].used_by_class(cls):
        reason += f"; --controller {args.controller} does not use it"
    degree = getattr(dynamics, "position_relative_degree", None)
    if OPTIONS["condition"].used_by_class(cls) and degree is not None and RELATIVE_DEGREE[condition] != degree:
        need = "'hocbf'" if degree == 2 else "'continuous' or 'discrete'"
        what = f"--condition {condition}" if source == "--condition" else f"{names['condition']}: {condition!r}"
        raise ValueError(f"{what}: the {scenario.model[0]} model has relative degree {degree} for the scenario's "
                         f"obstacles, which needs the condition {need} (set it, or leave the condition out: it "
                         "defaults to what the model needs)")
    if options.get("alpha2") is not None and condition != "hocbf":
        raise ValueError(f"{names['alpha2']}: only used with the condition 'hocbf', and the condition is {condition!r} "
                         f"({reason})")
    record = {"condition": condition, "condition_source": source, "condition_reason": reason,
              "options": {k: {"value": v, "source": sources[k]} for k, v in sorted(options.items())},
              "ignored": ignored}
    return options, names, record


def _run(args: argparse.Namespace) -> dict[str, Any]:
    seeds = parse_seeds(args.seeds)
    _check_used(args)
    gains = _gain_options(args)
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out: expected a directory (created if missing), got {args.out!r}, an existing file")
    scenario = _scenario(args)
    h0 = float(scenario.min_barrier(scenario.start_tensor()[:2]))
    if h0 < 0:
        print(
            f"warning: the start {list(scenario.start[:2])} is inside an obstacle (min_j h_j = {h0:.4g} < 0): every "
            "episode counts as collided; the controllers keep running and report their slack",
            file=sys.stderr,
        )
    for name in ("samples", "horizon"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name}: expected a positive integer, got {getattr(args, name)}")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps: expected a positive integer, got {args.max_steps}")
    if args.threads < 0:
        raise ValueError(f"--threads: expected a non-negative integer, got {args.threads}")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.plot_samples_at is not None and args.plot_samples_at < 0:
        raise ValueError(f"--plot-samples-at: expected a step >= 0, got {args.plot_samples_at}")
    dtype = None if args.dtype is None else getattr(torch, args.dtype)
    max_steps = args.max_steps if args.max_steps is not None else scenario.max_steps
    options, names, chosen = _controller_options(args, scenario)
    for name in chosen["ignored"]:
        print(f"note: scenario field controller.{name}: --controller {args.controller} does not take it (ignored)",
              file=sys.stderr)
    config = {
        "scenario": args.scenario,
        "scenario_spec": scenario.to_dict(),
        "controller": args.controller,
        "samples": args.samples,
        "horizon": args.horizon,
        "seeds": list(seeds),
        "form": options.get("form", OPTION_DEFAULTS["form"]),
        "backend": options.get("backend", OPTION_DEFAULTS["backend"]),
        "alpha": options.get("alpha"),
        "max_steps": max_steps,
        "gap": args.gap,
        "condition": chosen["condition"],
        "condition_source": chosen["condition_source"],
        "condition_reason": chosen["condition_reason"],
        "alpha2": options.get("alpha2"),
        "c": options.get("c"),
        "delta": options.get("delta"),
        "lambda": options.get("lambda_"),
        "controller_options": chosen["options"],
        "ignored_options": chosen["ignored"],
        "dynamics": scenario.to_dict()["dynamics"],
        "dtype": args.dtype,
        "disturbance": list(scenario.disturbance),
        "goal_distance": scenario.to_dict()["goal_distance"],
        "gains": None if args.gains is None else {
            "file": args.gains, "c": gains["c"],
            "alpha": gains["alpha"] if isinstance(gains["alpha"], float) else "learned (ClassKNet)"},
    }

    def make(seed: int):
        # num_threads=None: --threads sets torch's count for the whole run (a scenario's controller.num_threads wins)
        kw = {"form": OPTION_DEFAULTS["form"], "backend": OPTION_DEFAULTS["backend"], "alpha": None, "num_threads": None,
              **options, **gains}  # the tuned gains of --gains last
        return build_controller(args.controller, scenario, samples=args.samples, horizon=args.horizon, seed=seed,
                                dtype=dtype, **kw)

    # Build the first controller before writing anything: invalid options fail without partial output (and
    # before matplotlib and TensorBoard are imported, about half a second on a 2-core machine).
    try:
        first = make(seeds[0])
    except ValueError as err:
        raise flag_error(err, names) from None
    # the gains as built (``alpha`` above is the flag's or file's value, None for the default: 1 / (2 dt) or 5)
    config["params"] = controller_params(first)
    from tqdm import tqdm

    from .plotting import plot_animation, plot_costs, plot_samples, plot_trajectories
    from .tb import episode_writer, log_episode

    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out: cannot create the directory {args.out!r}: {err.strerror or err}") from None
    record_at = () if args.plot_samples_at is None else (args.plot_samples_at,)

    records: list[dict[str, Any]] = []
    results: list[EpisodeResult] = []
    done_steps: list[int] = []
    n_reached = 0

    def summary_text() -> str:
        if not done_steps:
            return ""
        return f", reached {n_reached}/{len(done_steps)}, median {statistics.median(done_steps):g} steps"

    bar = tqdm(seeds, desc=f"{args.controller} K={args.samples} T={args.horizon}", unit="seed",
               disable=args.quiet, file=sys.stderr)
    for seed in bar:
        ctrl = first if seed == seeds[0] else make(seed)

        def progress(step: int, seed: int = seed) -> None:
            bar.set_postfix_str(f"seed {seed} step {step}/{max_steps}{summary_text()}", refresh=step % 10 == 0)

        writer = episode_writer(os.path.join(args.out, "tb"), seed, config)
        try:
            result = run_episode(ctrl, scenario, max_steps=max_steps, writer=writer,
                                 record_samples_at=record_at, seed=seed, on_step=progress)
            log_episode(writer, result)
        finally:
            writer.close()
        done_steps.append(result.steps)
        n_reached += result.reached
        bar.set_postfix_str(f"last {result.steps} steps{summary_text()}")
        if result.failure is not None:
            print(f"warning: seed {seed}: episode stopped: {result.failure}", file=sys.stderr)
        records.append(record_of(seed, result))
        results.append(result)
        if args.plot_samples_at in result.samples:
            states, costs = result.samples[args.plot_samples_at]
            plot_samples(scenario, states, costs, os.path.join(args.out, f"samples_{seed}.png"),
                         f"{args.controller}: samples at t = {args.plot_samples_at * scenario.dt:.2f} s, seed {seed}",
                         executed=result.states[: args.plot_samples_at + 1], time=args.plot_samples_at * scenario.dt)
        if args.gif:
            plot_animation(scenario, result, os.path.join(args.out, f"episode_{seed}.gif"),
                           f"{args.controller}, {args.scenario}, seed {seed}", stride=2)
    bar.close()

    metrics = {"config": config, "records": records, "summary": summarize(records)}
    with open(os.path.join(args.out, "metrics.json"), "w", encoding="utf-8") as fh:
        json.dump(metrics, fh, indent=2, allow_nan=False)
        fh.write("\n")
    labels = [f"seed {s}" for s in seeds]
    title = f"{args.controller}, {args.scenario}, K={args.samples}, T={args.horizon}"
    plot_trajectories(scenario, results, os.path.join(args.out, "trajectories.png"), title, labels=labels)
    plot_costs(results, os.path.join(args.out, "costs.png"), title, labels=labels, dt=scenario.dt)
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``torch-mppi-cbf``; returns the exit code (0 ok, 2 usage or value error; an experiment
    subcommand's own codes, :data:`SUBCOMMANDS`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SUBCOMMANDS:
        return _experiment(argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its message; return instead of exiting
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        metrics = _run(args)
    except ValueError as exc:
        print(f"error: {flag_error(exc)}", file=sys.stderr)
        return 2
    s = metrics["summary"]
    print(f"{args.out}/metrics.json: success_rate={s['success_rate']:.3f} collision_rate={s['collision_rate']:.3f} "
          f"median_steps={s['median_steps']} median_ms_per_step={s['median_ms_per_step']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
