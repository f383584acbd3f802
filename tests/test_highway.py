"""The highway-env driving example (torch_mppi_cbf.app.highway; the optional extra [sim], skipped without it)."""

import json
import math

import pytest
import torch

from torch_mppi_cbf.app import highway as H

pytest.importorskip("gymnasium")
pytest.importorskip("highway_env")


def test_lane_cost_against_its_closed_form():
    cost = H.LaneCost(lanes=3, lane_width=4.0, speed_ref=30.0, w_y=2.0, w_v=0.5, w_theta=3.0, w_u=0.1)
    cost.w_road = 7.0
    x = torch.tensor([[0.0, 5.0, 0.1, 28.0], [10.0, -1.0, -0.2, 31.0], [3.0, 11.5, 0.0, 30.0]])
    u = torch.tensor([[1.0, 0.1], [-2.0, 0.0], [0.0, 0.0]])
    lateral = torch.tensor([1.0, 1.0, 3.5 ** 2])  # lane centres 0, 4, 8: 5 -> 4, -1 -> 0, 11.5 -> 8
    # the road is [-2, 10]: the centre may go 5 m from its centre line y = 4 with the 2 m wide body on it
    off_road = torch.tensor([0.0, 0.0, 2.5 ** 2])
    effort = (u[:, 0] / H.A_MAX) ** 2 + (u[:, 1] / H.STEER_MAX) ** 2
    expected = 2.0 * lateral + 0.5 * (x[:, 3] - 30.0) ** 2 + 3.0 * x[:, 2] ** 2 + 0.1 * effort + 7.0 * off_road
    torch.testing.assert_close(cost(x, u), expected)


def test_observation_goes_into_the_cars_barrier_and_the_model_is_highway_envs():
    import gymnasium as gym
    import highway_env  # noqa: F401

    s = H.HighwaySettings(samples=8, horizon=3)
    env = gym.make("highway-v0", config=s.env_config())
    obs, _ = env.reset(seed=3)
    ctrl = H.build_controller("mppi-cbf", s, seed=0)
    x, cars = H.observe(env, s, obs)
    ego = env.unwrapped.vehicle
    assert x.tolist() == pytest.approx([ego.position[0], ego.position[1], ego.heading, ego.speed])
    ctrl.barrier.update(**cars, t=0.0)  # StoppingDistance writes into the car boxes it wraps
    seen = ctrl.barrier.obstacles
    present = torch.as_tensor(obs[1:, 0] > 0.5)
    assert bool((seen.mask == present).all())
    torch.testing.assert_close(seen.centers[present], torch.as_tensor(obs[1:, 1:3], dtype=seen.centers.dtype)[present])
    # the controller's model is highway-env's vehicle: a control period is 3 Euler substeps of 1/15 s with the
    # action held, which the same model at dt = 1/15 reproduces (to float32 rounding)
    u = torch.tensor([1.5, 0.05])
    obs, *_ = env.step((u / torch.tensor([H.A_MAX, H.STEER_MAX])).tolist())
    fine = type(ctrl.dynamics)(dt=1 / 15, wheelbase=H.CAR_LENGTH, speed_state=True, reference="center")
    pred = x.double()
    for _ in range(3):
        pred = fine.step(pred, u.double())
    got = torch.tensor([ego.position[0], ego.position[1], ego.heading, ego.speed], dtype=torch.float64)
    torch.testing.assert_close(pred, got, rtol=0, atol=1e-4)
    env.close()


@pytest.mark.parametrize("name,barrier", [(n, "stopping") for n in H.CONTROLLERS] + [("mppi-cbf", "position")])
def test_each_controller_drives_a_few_steps(name, barrier):
    s = H.HighwaySettings(samples=16, horizon=5, barrier=barrier)
    r = H.run_episode(name, seed=0, s=s, steps=3)
    assert r.steps == 3 and not r.crashed
    assert math.isfinite(r.mean_speed) and r.mean_speed > 15.0  # highway-env starts the ego at ~25 m/s
    assert r.call_ms_mean > 0 and (r.infeasible_share is None) == (name == "mppi")


def test_cli_quick_run_writes_records_and_a_summary(tmp_path):
    from torch_mppi_cbf.app.cli import main

    assert main(["bench", "highway", "--quick", "--controllers", "mppi,filtered", "--out", str(tmp_path)]) == 0
    lines = (tmp_path / "records.jsonl").read_text().splitlines()
    assert [json.loads(x)["controller"] for x in lines] == ["mppi", "mppi", "filtered", "filtered"]
    assert "| filtered |" in (tmp_path / "summary.md").read_text()


def test_bad_arguments_name_the_flag(capsys):
    from torch_mppi_cbf.app.cli import main

    assert main(["bench", "highway", "--controllers", "mppi,ppo"]) == 2
    assert "--controllers" in capsys.readouterr().err
    assert main(["bench", "highway", "--seeds", "3"]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["bench", "highway", "--boxes", "corners"]) == 2
    assert "--boxes" in capsys.readouterr().err
    with pytest.raises(ValueError, match="barrier"):
        H.build_controller("mppi-cbf", H.HighwaySettings(barrier="walls"), seed=0)


def test_the_cbf_controllers_get_the_stopping_distance_barrier_and_mppi_the_boxes():
    from torch_mppi_cbf import StoppingDistance
    from torch_mppi_cbf.cbf.shapes import BoxObstacles

    s = H.HighwaySettings(samples=8, horizon=3)
    assert isinstance(H.build_controller("mppi", s, 0).barrier, BoxObstacles)
    for name in ("mppi-cbf", "filtered"):
        ctrl = H.build_controller(name, s, 0)
        assert isinstance(ctrl.barrier, StoppingDistance) and ctrl.barrier.a_max == H.A_MAX
        assert ctrl.barrier.boxes == "axes" and ctrl.barrier.a_lat == H.A_MAX  # the documented clearance
        assert ctrl.condition == "continuous"
    assert H.build_controller("filtered", H.HighwaySettings(boxes="distance"), 0).barrier.boxes == "distance"
    assert H.build_controller("mppi-cbf", H.HighwaySettings(barrier="position"), 0).condition == "hocbf"
