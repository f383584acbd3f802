r"""Driving in highway-env traffic: the ego as a kinematic bicycle, the other cars as live obstacles.

A client nobody here wrote: `highway-env <https://github.com/Farama-Foundation/HighwayEnv>`_ (``highway-v0``,
the optional extra ``[sim]``), continuous acceleration and steering, the policy at 5 Hz. Each control step

1. reads the ego's state from the simulator, ``x = (p_x, p_y, theta, v)`` of its centre, and the other cars
   from the ``Kinematics`` observation (absolute positions, velocities, headings; the ``presence`` flag);
2. writes the cars into the controller's barrier in place (:meth:`~torch_mppi_cbf.cbf.barriers.ObstacleRows.update`,
   a fixed capacity, absent rows masked, positions at the observation time ``t``) and calls ``ctrl(x, t)``;
3. sends the action, scaled to highway-env's ``[-1, 1]`` (acceleration ``+-5 m/s^2``, steering ``+-pi/4``).

The model is highway-env's own vehicle model: ``KinematicBicycle(dt=0.2, wheelbase=5, speed_state=True,
reference="center")`` (highway-env integrates the same equations at 15 Hz with the action held for the
control period). A car is the box of the two car bodies' Minkowski sum (``(L_1 + L_2) x (W_1 + W_2)`` plus
a margin, axis-aligned with that car's heading; exact when the two headings agree), moving at its observed
velocity; MPPI-CBF and FilteredMPPI keep the stopping-distance barrier of each box by its axes
(``StoppingDistance(..., boxes="axes")``: a car beside another's long side is not asked to brake for it).
The running cost keeps a lane (the squared lateral offset from the nearest lane centre), a
reference speed, a small heading and the road (a steep penalty beyond its edges: highway-env does not end an
episode off the road, and barrier rows for the road edges would couple the steering's chance constraint to
both edges at once); plain MPPI adds the paper's indicator penalty on the cars' rows. The temperature is automatic (``lambda_="auto"``), so no cost scale is
tuned.

Crash: highway-env's own collision flag (rotated rectangles). Speed: the ego's mean speed over the
episode. Time per call: the controller call alone, one thread.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from ..cbf.stopping import BOX_CLEARANCES

__all__ = ["HighwaySettings", "LaneCost", "build_controller", "run_episode", "main", "CONTROLLERS"]

CONTROLLERS = ("mppi", "mppi-cbf", "filtered")
BARRIERS = ("stopping", "position")
A_MAX = 5.0
STEER_MAX = math.pi / 4
CAR_LENGTH, CAR_WIDTH = 5.0, 2.0


@dataclass
class HighwaySettings:
    """The documented settings of the driving example (every run's record carries them)."""

    lanes: int = 3
    density: float = 1.25
    duration: int = 40  # highway-env's episode length, seconds of simulated time (200 control steps at 5 Hz)
    cars: int = 6  # observed cars, the nearest (the barrier's capacity)
    samples: int = 100
    horizon: int = 15
    dt: float = 0.2
    speed_ref: float = 30.0
    lane_width: float = 4.0
    margin: float = 0.5  # added to each side of the car boxes (m)
    noise_accel: float = 2.0  # sampling std of the acceleration (m/s^2)
    noise_steer: float = 0.03  # sampling std of the steering angle (rad): at 25 m/s about 0.15 rad/s of yaw rate
    barrier: str = "stopping"  # "stopping": StoppingDistance + condition "continuous"; "position": the boxes + "hocbf"
    alpha: float = 5.0  # the stopping-distance barrier's gain (docs/driving.md)
    boxes: str = "axes"  # the stopping-distance barrier's clearance to the car boxes (StoppingDistance's boxes)
    a_lat: float = 5.0  # boxes="axes": the lateral braking by steering (m/s^2)
    eps: float = 0.01  # the stopping-distance barrier's regularisation at contact (m)
    alpha2: float = 1.0  # condition "hocbf" only
    collision_penalty: float = 1e4
    extra: dict = field(default_factory=dict)

    def env_config(self) -> dict:
        return {
            "action": {"type": "ContinuousAction"},
            "lanes_count": self.lanes,
            "vehicles_density": self.density,
            "duration": self.duration,
            "policy_frequency": round(1.0 / self.dt),
            "observation": {
                "type": "Kinematics", "vehicles_count": self.cars + 1, "absolute": True, "normalize": False,
                "features": ["presence", "x", "y", "vx", "vy", "heading"], "see_behind": True, "clip": False,
            },
        }


class LaneCost(nn.Module):
    r"""Lane keeping at a reference speed on a road of ``lanes`` lanes of width ``w``:

    .. math:: q = w_y \min_l (p_y - y_l)^2 + w_v (v - v_\mathrm{ref})^2 + w_	heta 	heta^2
              + w_u (a^2 / a_\max^2 + \delta^2 / \delta_\max^2) + w_\mathrm{road}\,\mathrm{relu}(|p_y - y_c| - e)^2,

    ``y_l = 0, w, 2w, ...`` the lane centres, ``y_c`` the road's centre line and ``e`` the largest offset
    from it that keeps the car's body (width 2 m) on the road."""

    def __init__(self, lanes: int, lane_width: float, speed_ref: float, w_y: float = 1.0, w_v: float = 1.0,
                 w_theta: float = 20.0, w_u: float = 0.1, w_road: float = 100.0) -> None:
        super().__init__()
        self.register_buffer("centres", torch.arange(lanes, dtype=torch.get_default_dtype()) * lane_width)
        self.road_centre, self.edge = (lanes - 1) * lane_width / 2, lanes * lane_width / 2 - CAR_WIDTH / 2
        self.speed_ref, self.w_y, self.w_v, self.w_theta, self.w_u, self.w_road = speed_ref, w_y, w_v, w_theta, w_u, w_road

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        y = x[..., 1]
        lateral = (y.unsqueeze(-1) - self.centres).square().amin(dim=-1)
        effort = (u[..., 0] / A_MAX).square() + (u[..., 1] / STEER_MAX).square()
        off_road = ((y - self.road_centre).abs() - self.edge).relu().square()
        return (self.w_y * lateral + self.w_v * (x[..., 3] - self.speed_ref).square()
                + self.w_theta * x[..., 2].square() + self.w_u * effort + self.w_road * off_road)


def cars_barrier(s: HighwaySettings):
    """``s.cars`` moving car boxes, all absent until :meth:`~torch_mppi_cbf.cbf.shapes.BoxObstacles.update`."""
    from ..cbf.shapes import BoxObstacles

    return BoxObstacles.with_capacity(s.cars, moving=True)


def build_controller(name: str, s: HighwaySettings, seed: int):
    """One of :data:`CONTROLLERS` on the ego's model with highway-env's action limits."""
    from .. import MPPI, MPPICBF, FilteredMPPI
    from ..cbf.stopping import StoppingDistance
    from ..dynamics import KinematicBicycle

    if name not in CONTROLLERS:
        raise ValueError(f"controller: must be one of {sorted(CONTROLLERS)}, got {name!r}")
    model = KinematicBicycle(dt=s.dt, wheelbase=CAR_LENGTH, speed_state=True, reference="center")
    common = dict(
        num_samples=s.samples, horizon=s.horizon, lambda_="auto", seed=seed,
        noise_sigma=torch.diag(torch.tensor([s.noise_accel, s.noise_steer]) ** 2),
        u_min=[-A_MAX, -STEER_MAX], u_max=[A_MAX, STEER_MAX], u_init=[0.0, 0.0],
    )
    if s.barrier not in BARRIERS:
        raise ValueError(f"barrier: must be one of {sorted(BARRIERS)}, got {s.barrier!r}")
    cost, cars = LaneCost(s.lanes, s.lane_width, s.speed_ref), cars_barrier(s)
    if name == "mppi":  # the indicator penalty on contact with the cars
        return MPPI(model, cost, cars, collision_penalty=s.collision_penalty, **common, **s.extra)
    if s.barrier == "stopping":
        barrier = StoppingDistance(cars, model, a_max=A_MAX, boxes=s.boxes, a_lat=s.a_lat, eps=s.eps)
        cbf = dict(condition="continuous", alpha=s.alpha)
    else:
        barrier, cbf = cars, dict(condition="hocbf", alpha=s.alpha, alpha2=s.alpha2)
    if name == "filtered":
        return FilteredMPPI(model, cost, barrier, **cbf, **common, **s.extra)
    return MPPICBF(model, cost, barrier, **cbf, **common, **s.extra)


def observe(env, s: HighwaySettings, obs) -> tuple[torch.Tensor, dict]:
    """The ego's state ``(p_x, p_y, theta, v)`` and the observed cars as :meth:`BoxObstacles.update` fields."""
    ego = env.unwrapped.vehicle
    dtype = torch.get_default_dtype()
    x = torch.tensor([ego.position[0], ego.position[1], ego.heading, ego.speed], dtype=dtype)
    o = torch.as_tensor(obs[1:], dtype=dtype)  # rows: presence, x, y, vx, vy, heading
    size = torch.tensor([2 * CAR_LENGTH + 2 * s.margin, 2 * CAR_WIDTH + 2 * s.margin], dtype=dtype)
    cars = dict(centers=o[:, 1:3], sizes=size.expand(o.shape[0], 2), angles=o[:, 5], velocities=o[:, 3:5],
                mask=o[:, 0] > 0.5)
    return x, cars


@dataclass
class EpisodeRecord:
    controller: str
    seed: int
    steps: int
    crashed: bool
    mean_speed: float
    distance: float
    call_ms_mean: float
    call_ms_max: float
    infeasible_share: float | None
    min_ess: float


def run_episode(name: str, seed: int, s: HighwaySettings, steps: int | None = None) -> EpisodeRecord:
    """One episode of ``highway-v0`` at ``seed`` (the traffic) driven by controller ``name`` (seeded ``seed``)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    from ..solver.safe_distribution import Status

    env = gym.make("highway-v0", config=s.env_config())
    obs, _ = env.reset(seed=seed)
    ctrl = build_controller(name, s, seed)
    cars = ctrl.barrier
    steps = steps or int(s.duration / s.dt)
    speeds, times, infeasible, ess, crashed, x0 = [], [], [], [], False, None
    scale = torch.tensor([A_MAX, STEER_MAX])
    for k in range(steps):
        t = k * s.dt
        x, seen = observe(env, s, obs)
        x0 = x if x0 is None else x0
        cars.update(**seen, t=t)
        start = time.perf_counter()
        with torch.no_grad():  # driving, not tuning: no derivative w.r.t. alpha and c (as pytorch_mppi's command())
            u = ctrl(x, t)
        times.append(time.perf_counter() - start)
        last = ctrl.last
        ess.append(float(last.ess.min()) if last is not None and last.ess is not None else float("nan"))
        if name != "mppi":  # the share of the step's safe-distribution programs (or action filters) needing slack
            status = last.status  # (K, T): each sample's program or filter at each horizon step
            infeasible.append(float((status == Status.INFEASIBLE).double().mean()))
        action = (u.detach() / scale).clamp(-1.0, 1.0).tolist()
        obs, _, terminated, truncated, info = env.step(action)
        speeds.append(float(info["speed"]))
        if info.get("crashed", False):
            crashed = True
            break
        if terminated or truncated:
            break
    env.close()
    ego = env.unwrapped.vehicle
    return EpisodeRecord(
        controller=name, seed=seed, steps=len(speeds), crashed=crashed, mean_speed=sum(speeds) / len(speeds),
        distance=float(ego.position[0] - float(x0[0])), call_ms_mean=1e3 * sum(times) / len(times),
        call_ms_max=1e3 * max(times), infeasible_share=(sum(infeasible) / len(infeasible)) if infeasible else None,
        min_ess=min(ess) if ess else float("nan"),
    )


def summarize(records: list[EpisodeRecord]) -> list[dict]:
    """Per controller: crashes, mean speed (over episodes, with the spread), time per call (mean and the
    largest of any step), the share of programs needing slack."""
    rows = []
    for name in dict.fromkeys(r.controller for r in records):
        rs = [r for r in records if r.controller == name]
        speeds = torch.tensor([r.mean_speed for r in rs], dtype=torch.float64)
        shares = [r.infeasible_share for r in rs if r.infeasible_share is not None]
        rows.append(dict(
            controller=name, episodes=len(rs), crashed=sum(r.crashed for r in rs),
            mean_speed=float(speeds.mean()), speed_std=float(speeds.std()) if len(rs) > 1 else 0.0,
            call_ms_mean=sum(r.call_ms_mean * r.steps for r in rs) / sum(r.steps for r in rs),
            call_ms_max=max(r.call_ms_max for r in rs),
            infeasible_share=(sum(shares) / len(shares)) if shares else None,
        ))
    return rows


def table(rows: list[dict]) -> str:
    """The summary as a markdown table."""
    out = ["| controller | crashed | mean speed (m/s) | time per call, mean / max (ms) | programs needing slack |",
           "|---|---|---|---|---|"]
    for r in rows:
        share = "-" if r["infeasible_share"] is None else f"{100 * r['infeasible_share']:.1f} %"
        out.append(f"| {r['controller']} | {r['crashed']}/{r['episodes']} | {r['mean_speed']:.1f} +- {r['speed_std']:.1f} | "
                   f"{r['call_ms_mean']:.0f} / {r['call_ms_max']:.0f} | {share} |")
    return "\n".join(out)


def build_parser(prog: str) -> argparse.ArgumentParser:
    d = HighwaySettings()
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help=f"comma-separated, of {sorted(CONTROLLERS)}")
    p.add_argument("--seeds", default="0:10", help="START:STOP, highway-env's traffic seeds (and the controllers')")
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (default: the whole duration)")
    p.add_argument("--samples", type=int, default=d.samples)
    p.add_argument("--horizon", type=int, default=d.horizon)
    p.add_argument("--cars", type=int, default=d.cars, help="observed cars (the nearest), the barrier's capacity")
    p.add_argument("--barrier", choices=BARRIERS, default=d.barrier,
                   help="stopping: StoppingDistance, condition continuous; position: the car boxes, condition hocbf")
    p.add_argument("--alpha", type=float, default=d.alpha)
    p.add_argument("--boxes", choices=BOX_CLEARANCES, default=d.boxes,
                   help="--barrier stopping: the clearance to the car boxes (StoppingDistance's boxes)")
    p.add_argument("--objective", choices=("floor", "explore", "paper"), default=None, help="MPPI-CBF's program objective")
    p.add_argument("--alpha2", type=float, default=d.alpha2, help="the second gain of --barrier position (hocbf)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="2 seeds, 5 steps, K = 16, T = 5: a smoke run")
    p.add_argument("--out", default="runs/highway", help="records.jsonl and summary.md go here")
    return p


def main(argv=None, prog: str = "torch-mppi-cbf bench highway") -> int:
    a = build_parser(prog).parse_args(argv)
    names = a.controllers.split(",")
    for name in names:
        if name not in CONTROLLERS:
            raise ValueError(f"--controllers: each must be one of {sorted(CONTROLLERS)}, got {name!r}")
    try:
        import gymnasium  # noqa: F401
        import highway_env  # noqa: F401
    except ImportError as exc:
        raise ValueError(f"the highway benchmark needs the optional extra: pip install -e '.[sim]' ({exc})") from None
    from .cli import parse_seeds

    seeds = parse_seeds(a.seeds)
    extra = {} if a.objective is None else {"objective": a.objective}
    s = HighwaySettings(samples=a.samples, horizon=a.horizon, cars=a.cars, barrier=a.barrier, alpha=a.alpha, alpha2=a.alpha2,
                        boxes=a.boxes, extra=extra)
    steps = a.steps
    if a.quick:
        seeds, steps, s.samples, s.horizon = range(seeds.start, seeds.start + 2), 5, 16, 5
    torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    with (out / "records.jsonl").open("w") as f:
        for name in names:
            for seed in seeds:
                r = run_episode(name, seed, s, steps)
                records.append(r)
                f.write(json.dumps(dict(asdict(r), settings=asdict(s))) + "\n")
                f.flush()
                print(f"{name} seed {seed}: {'crashed' if r.crashed else 'no crash'} after {r.steps} steps, "
                      f"{r.mean_speed:.1f} m/s, {r.call_ms_mean:.0f} ms per call", flush=True)
    text = table(summarize(records))
    command = " ".join([prog, *(argv if argv is not None else __import__("sys").argv[1:])])
    (out / "summary.md").write_text(f"`{command}`\n\n{text}\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(prog="python -m torch_mppi_cbf.app.highway"))
