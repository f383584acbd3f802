r"""Running episodes into records: one robot (:func:`run_single`) or ``E`` environments of one batched
controller (:func:`run_batch`), under the same :class:`~torch_mppi_cbf.sim.loop.Rules` and with the same record.

Both are the package's one closed loop (:class:`~torch_mppi_cbf.sim.loop.Loop`) with the engine's observers.

**Rules** (:class:`~torch_mppi_cbf.sim.loop.Rules`). An episode ends when the robot reaches the goal
(``||p - p_d|| <= goal_tolerance``), at the step limit, at a non-finite action or state, and, if the rules
say so, at the first collision (``min_j h_j(x_t, t) < 0``) or the first stall (less than
``stall_progress`` metres closer to the goal over ``stall_window`` steps). An episode that ends unreached
with the stall condition holding at its last step is a **deadlock**. Stopping at the first event is the
same as truncating a longer episode there (the states up to it do not depend on what follows), which is
how a single-robot episode, run by :func:`torch_mppi_cbf.sim.runner.run_episode`, gets the same rules.

**Batches.** :func:`run_batch` builds one controller over ``E`` environments (the scenes'
:class:`~torch_mppi_cbf.sim.loop.SceneBatch`: one barrier of every obstacle kind with an environment
dimension, one goal per scene) and steps them together; an environment whose episode ended is frozen (its
state stays fixed, its later actions are discarded). Each environment's plant draws its disturbance
from its own generator, seeded with :func:`~torch_mppi_cbf.sim.plant.plant_seed` of its episode's seed, so
its disturbance does not depend on the batch. The controller's sampling noise does: one generator
(seeded with the batch's first episode's seed) draws the ``(E, K, T, m)`` noise of the batch, so an
environment's samples differ from a ``E = 1`` run. With ``E = 1`` the batch reproduces
:func:`~torch_mppi_cbf.sim.runner.run_episode` exactly. The time per step of a batch is the batch's, not one
robot's latency.

**Diagnostics** (``Keep(diagnostics=True)``, batched episodes): at every step, the CBF condition rows of
the controller (:meth:`~torch_mppi_cbf.controllers.base.SamplingController.rows`) at the *executed*
action ``u`` give each row's residual ``r_j = -b_j`` (the condition holds at ``u`` iff ``r_j >= 0``); the
row with the least residual is the critical one, with its disturbance spread ``||sigma * a_j||`` (the
standard deviation of ``a_j^T w``). The state the step would reach without the disturbance gives
``h_det`` (at the next state's time). A collision entering at step ``t`` is then attributed to its step
``t - 1``: ``"disturbance"`` (``h_det >= 0``: without the disturbance the state would have stayed
outside; the record says whether the action also broke the condition there), else ``"condition
violated"`` (the disturbance-free step enters, and the executed action broke the CBF condition, some
``r_j < 0``), else ``"Euler step"`` (the condition held at the start of the step, the discrete step
crossed anyway).
"""

from __future__ import annotations

import math
import os
import shutil
import time
import traceback
from dataclasses import asdict
from typing import Any, Sequence

import torch

from ..sim.loop import EpisodeLog, Loop, Rules, SceneBatch, Step, stall_step
from ..sim.runner import EpisodeResult, run_episode
from ..sim.scenarios import Scenario
from .grid import Episode, Keep
from .records import EpisodeRecord, rounded

__all__ = ["Rules", "SceneBatch", "SolverTimer", "controller_params", "run_single", "run_batch", "stall_step",
           "make_record", "error_record"]


def goal_distance(states: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``||p - p_d||`` of states ``(..., n)`` (position first) -> ``(...)``."""
    return torch.linalg.vector_norm(states[..., :2] - goal, dim=-1)


def truncate(result: EpisodeResult, end: int) -> EpisodeResult:
    """``result`` cut after ``end`` executed steps (as if the episode had stopped there)."""
    if end >= result.steps:
        return result
    ms = result.step_ms[:end]
    return EpisodeResult(
        states=result.states[: end + 1], actions=result.actions[:end], step_costs=result.step_costs[:end],
        min_barrier=result.min_barrier[: end + 1], safe_fraction=result.safe_fraction[:end], ess=result.ess[:end],
        solver_ms=result.solver_ms[:end], step_ms=ms, ms_per_step=float(ms.mean()) if end else math.nan,
        reached=False, collided=bool((result.min_barrier[: end + 1] < 0).any()), steps=end, failure=None,
        samples={t: s for t, s in result.samples.items() if t < end},
        clearance=None if result.clearance is None else result.clearance[: end + 1],
    )  # fmt: skip


def apply_rules(result: EpisodeResult, scenario: Scenario, rules: Rules) -> tuple[EpisodeResult, bool]:
    """``(result truncated at the first stopping event of the rules, deadlocked)``."""
    d = goal_distance(result.states, scenario.goal_tensor(result.states.dtype))
    end = result.steps
    if rules.stop_on_collision:
        hit = (result.min_barrier < 0).nonzero()
        if hit.numel():
            end = min(end, int(hit[0]))
    if rules.stop_on_stall:
        s = stall_step(d, rules)
        if s is not None:
            end = min(end, s)
    result = truncate(result, end)
    deadlocked = result.failure is None and bool(rules.deadlocked(d, result.steps, result.reached))
    return result, deadlocked


def controller_params(ctrl: torch.nn.Module) -> dict[str, Any]:
    """The gains a record was produced with (``--resume`` reuses a record only if they still match)."""
    out: dict[str, Any] = {}
    for name in ("alpha", "c", "lambda_", "gamma", "delta", "slack_penalty", "condition", "backend", "form"):
        value = getattr(ctrl, name, None)
        if isinstance(value, torch.Tensor):
            value = float(value.detach())
        if isinstance(value, float):
            value = float(f"{value:.6g}")  # equal across processes, robust to float32 round trips
        if value is not None:
            out[name] = value
    penalty = getattr(ctrl, "penalty", None)
    out["collision_penalty"] = float(getattr(penalty, "weight", 0.0)) if penalty is not None else 0.0
    dist = getattr(ctrl, "disturbance_scale", None)
    if isinstance(dist, torch.Tensor):
        out["disturbance_sigma"] = [float(f"{v:.6g}") for v in dist.diagonal().tolist()]
    return out


class SolverTimer:
    """Wraps a controller so its ``last`` diagnostics also report ``solver_ms``.

    ``solver_ms`` is the wall-clock time spent inside the controller's
    :class:`~torch_mppi_cbf.SafeDistributionLayer` submodules during the call (forward pre/post hooks on
    the backend module, which every solve goes through); controllers without one report none (NaN in
    the record, left out of TensorBoard).
    """

    def __init__(self, ctrl: torch.nn.Module) -> None:
        from ..solver.safe_distribution import SafeDistributionLayer

        self.ctrl = ctrl
        self.last: Any = None
        self._seconds = 0.0
        self._tic = 0.0
        self.layers = [m for m in ctrl.modules() if isinstance(m, SafeDistributionLayer)]
        for layer in self.layers:
            layer.solver.register_forward_pre_hook(self._start)
            layer.solver.register_forward_hook(self._stop)

    def _start(self, module, args) -> None:
        self._tic = time.perf_counter()

    def _stop(self, module, args, output) -> None:
        self._seconds += time.perf_counter() - self._tic

    def reset(self, seed: int | None = None) -> None:
        self.ctrl.reset(seed=seed)
        self.last = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self._seconds = 0.0
        u = self.ctrl(x)
        self.last = _DiagView(self.ctrl.last, 1e3 * self._seconds if self.layers else None)
        return u


class _DiagView:
    """The controller's diagnostics with a ``solver_ms`` attribute added (read-only delegation)."""

    def __init__(self, diag: Any, solver_ms: float | None) -> None:
        self._diag, self.solver_ms = diag, solver_ms

    def __getattr__(self, name: str) -> Any:
        return getattr(self._diag, name)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _nanmean(t: torch.Tensor) -> float | None:
    t = t[torch.isfinite(t)]
    return float(t.mean()) if t.numel() else None


def _outcome(result: EpisodeResult, deadlocked: bool) -> str:
    # Precedence: a collision is one even if a failure stopped the episode afterwards.
    if result.collided:
        return "collision"
    if result.success:
        return "success"
    if result.failure is not None:
        return "failure"
    return "deadlock" if deadlocked else "timeout"


def _base(episode: Episode, max_steps: int, params: dict[str, Any], rules: Rules, executor: dict[str, Any]) -> dict:
    d = episode.disturbance
    return {"key": episode.setup_key, "scene": episode.scene.as_dict(), "config": episode.config.as_dict(),
            "disturbance": list(d) if isinstance(d, tuple) else d, "seed": episode.seed, "max_steps": max_steps,
            "params": params,
            "rules": asdict(rules), "executor": executor}


def _requests(episode: Episode) -> dict[str, Any]:
    keep = episode.keep
    out = {"sample_steps": list(keep.sample_steps), "last_samples": keep.last_samples,
           "trajectory": keep.trajectory, "positions_kept": keep.positions, "diagnostics_kept": keep.diagnostics}
    if keep.digits != Keep().digits:  # the default precision goes unsaid
        out["digits"] = keep.digits
    return out


def make_record(episode: Episode, scenario: Scenario, result: EpisodeResult, params: dict[str, Any], rules: Rules,
                executor: dict[str, Any], diagnostics: dict[str, Any] | None = None) -> EpisodeRecord:
    """The record of a finished episode (``result`` from :func:`~torch_mppi_cbf.sim.runner.run_episode` or
    :func:`run_batch`), after the :class:`Rules` (truncation, deadlock); ``diagnostics`` go to its data."""
    result, deadlocked = apply_rules(result, scenario, rules)
    outcome = _outcome(result, deadlocked)
    data: dict[str, Any] = _requests(episode)
    if diagnostics is not None:
        data["diagnostics"] = diagnostics
    keep = episode.keep
    if keep.trajectory:
        data["states"] = rounded(result.states, keep.digits)
        data["step_costs"] = rounded(result.step_costs, keep.digits)
    if keep.positions:
        data["positions"] = rounded(result.states[:, :2], keep.digits)
    if keep.sample_steps:
        wanted = {t for t in keep.sample_steps if t in result.samples}
        if keep.last_samples and len(wanted) < len(keep.sample_steps) and result.samples:
            wanted.add(max(result.samples))
        data["samples"] = {str(t): {"states": rounded(result.samples[t][0].double()),
                                    "costs": rounded(result.samples[t][1].double())} for t in sorted(wanted)}
    return EpisodeRecord(
        **_base(episode, episode.steps(scenario), params, rules, executor), outcome=outcome,
        reached=bool(result.reached), collided=bool(result.collided), deadlocked=outcome == "deadlock",
        timed_out=outcome == "timeout", steps=int(result.steps),
        min_barrier=_finite(result.min_barrier_overall),
        min_clearance=_finite(result.min_clearance),
        safe_fraction=_finite(result.mean_safe_fraction), ess=_nanmean(result.ess),
        solver_ms=_nanmean(result.solver_ms), ms_per_step=_finite(result.ms_per_step),
        total_cost=_finite(result.total_cost), failure=result.failure, data=data,
    )  # fmt: skip


def error_record(episode: Episode, exc: BaseException, rules: Rules, executor: dict[str, Any]) -> EpisodeRecord:
    """The record of an episode that raised (a broken configuration must not lose the rest of a sweep)."""
    try:
        steps = episode.steps()
    except Exception:  # the scene itself may be what fails
        steps = episode.max_steps or 0
    return EpisodeRecord(**_base(episode, steps, {}, rules, executor), outcome="error", reached=False,
                         collided=False, deadlocked=False, timed_out=False, steps=0,
                         error="".join(traceback.format_exception_only(type(exc), exc)).strip(),
                         data=_requests(episode))


def run_single(episode: Episode, rules: Rules = Rules()) -> EpisodeRecord:
    """Run one episode with its own controller through :func:`~torch_mppi_cbf.sim.runner.run_episode`.

    The controller is built with the episode's seed; :func:`~torch_mppi_cbf.sim.runner.run_episode` reseeds
    it and the global generator with it and seeds the plant with ``plant_seed(seed)``. With
    ``keep.tensorboard`` the run ``<root>/<key>/<seed>`` is emptied first and then gets the per-step
    scalars and the episode summary. An exception becomes the record's ``error``.
    """
    executor = {"batch_size": 1}
    try:
        scenario = episode.scenario()
        max_steps = episode.steps(scenario)
        ctrl = episode.config.build(scenario, episode.seed, scenario.disturbance)
        params = controller_params(ctrl)
        timed = SolverTimer(ctrl)
        writer = None
        keep = episode.keep
        if keep.tensorboard is not None:
            from ..app.tb import episode_writer

            root = os.path.join(keep.tensorboard, episode.setup_key)
            shutil.rmtree(os.path.join(root, str(episode.seed)), ignore_errors=True)
            writer = episode_writer(root, episode.seed, {**episode.config.as_dict(), "scene": episode.scene.key,
                                                         "disturbance": list(scenario.disturbance),
                                                         "seed": episode.seed, "max_steps": max_steps, **params})
        # All steps are recorded when the last call may be needed; the record keeps only the wanted ones.
        record_at = range(max_steps) if keep.last_samples else keep.sample_steps
        try:
            with torch.no_grad():  # evaluation: no gradient w.r.t. alpha / c is needed
                result = run_episode(timed, scenario, max_steps=max_steps, writer=writer, record_samples_at=record_at,
                                     seed=episode.seed)
            if writer is not None:
                from ..app.tb import log_episode

                log_episode(writer, apply_rules(result, scenario, rules)[0])
        finally:
            if writer is not None:
                writer.close()
        return make_record(episode, scenario, result, params, rules, executor)
    except Exception as exc:
        return error_record(episode, exc, rules, executor)


def _check_batch(episodes: Sequence[Episode]) -> None:
    if not episodes:
        raise ValueError("episodes: expected at least one episode, got none")
    first = episodes[0]
    for i, ep in enumerate(episodes):
        if ep.config != first.config or ep.disturbance != first.disturbance:
            raise ValueError(f"episodes[{i}]: a batch runs one controller configuration and one disturbance; got "
                             f"{ep.config.key} / {ep.disturbance!r} after {first.config.key} / {first.disturbance!r}")


COMPACT_MIN = 4
"""Batches hold at least this many environments before they are compacted."""


def run_batch(episodes: Sequence[Episode], rules: Rules = Rules(), *, compact: bool = True) -> list[EpisodeRecord]:
    """Run ``E = len(episodes)`` episodes of one configuration and disturbance as one batched controller.

    See the module docstring. Sample rollouts and TensorBoard runs are not kept for batched episodes.
    An exception (the whole batch's) becomes every record's ``error``.

    With ``compact`` (default), once at most half of the controller's environments (of at least
    :data:`COMPACT_MIN`) are still running, the controller is rebuilt for the running ones only: their
    nominal sequences and clocks carry over, its generator is seeded afresh with a seed derived from the
    batch seed and the step (so the run stays reproducible), and the finished environments stop costing
    compute. The records' ``executor`` lists the compactions (``[step, environments, seed]``) and
    ``full_batch_ms``, the mean time per step while the controller held all ``E`` environments.
    Controllers without per-environment ``nominal`` and ``clock`` buffers or a ``num_envs`` option are
    not compacted.

    Raises:
        ValueError: episodes of different configurations or disturbances.
    """
    _check_batch(episodes)
    seed = episodes[0].seed
    E = len(episodes)
    executor = {"batch_size": E, "controller_seed": seed, "batch_seeds": [ep.seed for ep in episodes]}
    try:
        scenarios = [ep.scenario() for ep in episodes]
        world = SceneBatch(scenarios)
        disturbance = scenarios[0].disturbance
        cfg = episodes[0].config

        def make(subset: Sequence[Scenario], seed_: int, **extra: Any):
            # one scene: its own (unbatched) barrier and cost; else the scenes' batched ones
            target = subset[0] if len(subset) == 1 else world if len(subset) == E else SceneBatch(subset)
            return cfg.build(target, seed_, disturbance, **extra)

        ctrl = make(scenarios, seed)
        params = controller_params(ctrl)
        diagnose = any(ep.keep.diagnostics for ep in episodes)
        batch = _BatchObserver(ctrl, make, seed, E, compact, diagnose)
        loop = Loop(SolverTimer(ctrl), world, seeds=[ep.seed for ep in episodes], rules=rules,
                    limits=[ep.steps(sc) for ep, sc in zip(episodes, scenarios)], timed=True)
        log = EpisodeLog(loop)
        loop.observers += [log, batch]
        loop.advance()
        executor.update(batch.info())
        results = [log.result(loop, e) for e in range(E)]
        return [make_record(ep, sc, res, params, rules, {**executor, "batch_index": e},
                            _env_diagnostics(batch.steps, e, res) if ep.keep.diagnostics and batch.diagnose else None)
                for e, (ep, sc, res) in enumerate(zip(episodes, scenarios, results))]
    except Exception as exc:
        return [error_record(ep, exc, rules, {**executor, "batch_index": e}) for e, ep in enumerate(episodes)]


def _compactable(ctrl) -> bool:
    return isinstance(getattr(ctrl, "nominal", None), torch.Tensor) and isinstance(getattr(ctrl, "clock", None),
                                                                                  torch.Tensor)


class _BatchObserver:
    """The engine's observer of a batch: per-step CBF diagnostics, the time per step of the full batch, and
    the compaction (module docstring of :func:`run_batch`), which replaces the loop's controller."""

    def __init__(self, ctrl, make, seed: int, num_envs: int, compact: bool, diagnose: bool) -> None:
        self.ctrl, self.make, self.seed = ctrl, make, seed
        self.compact = compact and num_envs >= COMPACT_MIN and _compactable(ctrl)
        self.diagnose = diagnose and hasattr(ctrl, "rows") and hasattr(ctrl, "num_barrier_rows")
        self.steps: list[dict[str, torch.Tensor]] = []
        self.compactions: list[list[int]] = []
        self.full_ms: list[float] = []

    def info(self) -> dict[str, Any]:
        return {"compactions": self.compactions,
                "full_batch_ms": sum(self.full_ms) / len(self.full_ms) if self.full_ms else None}

    def on_step(self, loop: Loop, step: Step) -> None:
        E = loop.num_envs
        if self.diagnose:
            self.steps.append(_step_diagnostics(self.ctrl, loop, step))
        if len(step.held) == E:
            self.full_ms.append(step.ms)
        held = step.held
        running = (~loop.done)[held]
        if self.compact and len(held) >= COMPACT_MIN and 0 < int(running.sum()) <= len(held) // 2:
            pos = running.nonzero().flatten()
            seed_k = (self.seed * 1_000_003 + loop.t) % (2**31 - 1)
            try:
                new = self.make([loop.scenes.scenarios[e] for e in held[pos].tolist()], seed_k, num_envs=len(pos))
            except ValueError:  # a controller without the num_envs option: keep the full batch
                self.compact = False
                return
            new.reset(seed=seed_k)
            new.nominal.copy_(self.ctrl.nominal[pos])  # the warm start of the running environments carries over
            new.clock.copy_(self.ctrl.clock[pos])
            self.ctrl, loop.controller, loop.held = new, SolverTimer(new), held[pos]
            self.compactions.append([loop.t, len(pos), seed_k])


DIAG_TOL = 1e-6
"""A residual below ``-DIAG_TOL (1 + |b|)`` counts as a violated condition (not solver round-off)."""


def _step_diagnostics(ctrl, loop: Loop, step: Step) -> dict[str, torch.Tensor]:
    """Per environment ``(E,)``: the critical row's residual at the executed (saturated, disturbance-free)
    action, its disturbance spread, ``h`` now and at the disturbance-free next state (each at its time), the
    share of infeasible sample programs at horizon step 0, the action filter's infeasibility (module
    docstring)."""
    E, held, x = loop.num_envs, step.held, step.x
    u = loop.plant.saturate(step.u)
    dt = loop.scenes.dt
    ref = ctrl.noise_sigma if isinstance(getattr(ctrl, "noise_sigma", None), torch.Tensor) else x
    xh, uh = x[held].to(ref.dtype), u[held].to(ref.dtype)
    diag = ctrl.last
    t = getattr(diag, "time", None) if getattr(ctrl.barrier, "time_varying", False) else None
    A, b, _ = ctrl.rows(xh, uh, t)
    Jb = ctrl.num_barrier_rows
    res = -b[..., :Jb].double()
    tol = DIAG_TOL * (1.0 + b[..., :Jb].double().abs())
    j = res.argmin(-1)
    a = A[torch.arange(len(held)), j, :].double()
    spread = torch.linalg.vector_norm(a * loop.scenes.disturbance[held], dim=-1)
    status = getattr(diag, "status", None)
    infeasible = ((status[..., 0] == 1).double().mean(-1) if isinstance(status, torch.Tensor) and status.dim() == 3
                  else torch.full((len(held),), math.nan, dtype=torch.float64))
    fstat = getattr(diag, "filter_status", None)
    filt = (fstat == 1).double() if isinstance(fstat, torch.Tensor) else torch.zeros(len(held), dtype=torch.float64)

    def full(v: torch.Tensor) -> torch.Tensor:
        return torch.full((E,), math.nan, dtype=torch.float64).index_copy(0, held, v.detach().to("cpu", torch.float64))

    return {"residual": full(res.gather(-1, j[:, None]).squeeze(-1)), "violated": full((res < -tol).any(-1).double()),
            "spread": full(spread), "h": loop.scenes.min_barrier(x[:, :2], step.k * dt),
            "h_det": loop.scenes.min_barrier(loop.plant.dynamics.step(x, u)[:, :2], (step.k + 1) * dt),
            "infeasible": full(infeasible), "filter_infeasible": full(filt)}


def _env_diagnostics(steps: list[dict[str, torch.Tensor]], e: int, result: EpisodeResult) -> dict[str, Any]:
    """Environment ``e``'s diagnostics over its executed steps, and the cause of its collision if any."""
    S = result.steps
    if S == 0:
        return {"steps": 0, "cause": None}
    col = {name: torch.stack([d[name][e] for d in steps[:S]]) for name in steps[0]}
    hit = (result.min_barrier[1:] < 0).nonzero()
    cause, at = None, None
    if result.min_barrier[0] >= 0 and hit.numel():
        t = int(hit[0])  # the step whose action and disturbance took the state inside
        at = {name: _finite(float(v[t])) for name, v in col.items()}
        cause = ("disturbance" if col["h_det"][t] >= 0 else "condition violated" if col["violated"][t] > 0
                 else "Euler step")
        at["step"] = t
    return {"steps": S, "cause": cause, "at_collision": at,
            "violated_steps": int(col["violated"].nansum()), "worst_residual": _finite(float(col["residual"].min())),
            "infeasible_share": _finite(float(col["infeasible"].nanmean())) if col["infeasible"].isfinite().any() else None,
            "filter_infeasible_steps": int(col["filter_infeasible"].nansum()),
            "spread_mean": _finite(float(col["spread"].nanmean()))}
