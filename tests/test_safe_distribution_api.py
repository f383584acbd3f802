"""The public interface of :mod:`torch_mppi_cbf.solver.safe_distribution`: validation, broadcasting, dtypes, caching.

Uses ``backend="cvxpylayers"`` throughout (the default native backend is tested in its own file).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

from torch_mppi_cbf.solver import safe_distribution as sd
from torch_mppi_cbf.solver.safe_distribution import (
    SafeDistributionLayer,
    Status,
    chance_constant,
    solve_safe_distribution,
)

sys.path.insert(0, str(Path(__file__).parent))
from helpers import scs_converges  # noqa: E402

BK = "cvxpylayers"
B, J, m = 2, 2, 2


def default_c(batch: int) -> torch.Tensor:
    """``(batch,)`` the layer's default ``c = Phi^{-1}(1 - 0.002)``."""
    return torch.full((batch,), chance_constant(0.002), dtype=torch.float64)


def _inputs(dtype=torch.float64):
    A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.6, -0.8], [-0.3, 0.2]]], dtype=dtype)
    b = torch.tensor([[0.5, -2.0], [0.2, -1.5]], dtype=dtype)
    return A, b


@pytest.fixture(scope="module")
def layer():
    return SafeDistributionLayer(m, J, backend=BK)


# --------------------------------------------------------------------------------------------------
# ValueErrors


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(m=0, J=1), r"^m: expected a positive int, got 0"),
        (dict(m=2.0, J=1), r"^m: expected a positive int, got 2.0"),
        (dict(m=2, J=0), r"^J: expected a positive int, got 0"),
        (dict(m=2, J=1, form="chance"), r"^form: must be one of .*'gaussian'.*got 'chance'"),
        (dict(m=2, J=1, norm="nuc"), r"^norm: must be one of .*'spectral'.*got 'nuc'"),
        (dict(m=2, J=1, backend="osqp"), r"^backend: must be one of .*'native'.*got 'osqp'"),
        (dict(m=2, J=1, slack_penalty=0.0), r"^slack_penalty: expected a finite float > 0, got 0.0"),
        (dict(m=2, J=1, slack_penalty=math.inf), r"^slack_penalty: expected a finite float > 0, got inf"),
        (dict(m=2, J=1, backend="native", norm="spectral"), r"^norm: backend='native' supports norm='fro' only, got 'spectral'"),
    ],
)
def test_layer_constructor_errors(kwargs, match):
    kwargs.setdefault("backend", BK)
    with pytest.raises(ValueError, match=match):
        SafeDistributionLayer(**kwargs)


def _bad_calls():
    A, b = _inputs()
    nan = float("nan")
    cases = [
        # A
        (dict(A=A.numpy()), r"^A: expected a floating-point torch.Tensor of shape \(B, 2, 2\), got ndarray"),
        (dict(A=A.long()), r"^A: expected a floating-point torch.Tensor"),
        (dict(A=A[0]), r"^A: expected shape \(B, 2, 2\), got \(2, 2\)"),
        (dict(A=A[:, :1]), r"^A: expected shape \(B, 2, 2\), got \(2, 1, 2\)"),
        (dict(A=torch.cat([A, A], -1)), r"^A: expected shape \(B, 2, 2\), got \(2, 2, 4\)"),
        (dict(A=A.clone().index_put_((torch.tensor(0),), torch.tensor(nan, dtype=A.dtype))), r"^A: expected finite values"),
        (dict(A=A.clone().fill_(math.inf)), r"^A: expected finite values"),
        # b
        (dict(b=b[0]), r"^b: expected shape \(2, 2\), got \(2,\)"),
        (dict(b=b[:, :1]), r"^b: expected shape \(2, 2\), got \(2, 1\)"),
        (dict(b="x"), r"^b: expected a tensor or a number, got str"),
        (dict(b=b.to(torch.complex128)), r"^b: expected a real tensor, got dtype torch.complex128"),
        (dict(b=b.clone().fill_(nan)), r"^b: expected finite values"),
        (dict(b=b.clone().fill_(-math.inf)), r"^b: expected finite values"),
        # mu0
        (dict(mu0=torch.zeros(3)), r"^mu0: expected shape \(2,\) or \(2, 2\), got \(3,\)"),
        (dict(mu0=torch.zeros(3, 2)), r"^mu0: expected shape \(2,\) or \(2, 2\), got \(3, 2\)"),
        (dict(mu0=torch.tensor([0.0, nan])), r"^mu0: expected finite values"),
        (dict(mu0=torch.tensor([0.0, math.inf])), r"^mu0: expected finite values"),
        # P0
        (dict(P0=torch.eye(3)), r"^P0: expected shape \(2, 2\) or \(2, 2, 2\), got \(3, 3\)"),
        (dict(P0=torch.eye(2).expand(3, 2, 2)), r"^P0: expected shape \(2, 2\) or \(2, 2, 2\), got \(3, 2, 2\)"),
        (dict(P0=torch.eye(2) * nan), r"^P0: expected finite values"),
        (dict(P0=torch.eye(2) * math.inf), r"^P0: expected finite values"),
        # c
        (dict(c=0.0), r"^c: expected a finite float > 0, got 0.0"),
        (dict(c=-1.0), r"^c: expected a finite float > 0, got -1.0"),
        (dict(c=nan), r"^c: expected a finite float > 0, got nan"),
        (dict(c=math.inf), r"^c: expected a finite float > 0, got inf"),
        (dict(c=torch.tensor([1.0, -1.0])), r"^c: expected c > 0, got min -1.0"),
        (dict(c=torch.tensor(0.0)), r"^c: expected c > 0, got min 0.0"),
        (dict(c=torch.tensor([1.0, nan])), r"^c: expected finite values"),
        (dict(c=torch.tensor(math.inf)), r"^c: expected finite values"),
        (dict(c=torch.ones(3)), r"^c: expected a scalar or shape \(2,\), got \(3,\)"),
        # delta (only used when c is None)
        (dict(delta=0.0), r"^delta: expected a float in \(0, 0.5\), got 0.0"),
        (dict(delta=0.5), r"^delta: expected a float in \(0, 0.5\), got 0.5"),
        (dict(delta=-0.1), r"^delta: expected a float in \(0, 0.5\), got -0.1"),
        (dict(delta="0.1"), r"^delta: expected a float in \(0, 0.5\), got '0.1'"),
    ]
    return cases


@pytest.mark.parametrize("bad,match", _bad_calls())
def test_layer_forward_errors(layer, bad, match):
    A, b = _inputs()
    args = dict(A=A, b=b, mu0=None, P0=None, c=None)
    delta = bad.pop("delta", 0.002)
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        layer(args["A"], args["b"], args["mu0"], args["P0"], args["c"], delta=delta)


@pytest.mark.parametrize("bad,match", _bad_calls())
def test_solve_safe_distribution_errors(bad, match):
    A, b = _inputs()
    args = dict(A=A, b=b, mu0=None, P0=None)
    kwargs = dict(c=bad.pop("c", None), delta=bad.pop("delta", 0.002))
    args.update(bad)
    # solve_safe_distribution reads (J, m) from A: a wrong-rank A fails before the layer, and an A with
    # other (J, m) is a different problem, so the mismatch is reported by the argument that disagrees.
    if not isinstance(args["A"], torch.Tensor):
        match = r"^A: expected a tensor of shape \(B, J, m\), got ndarray"
    elif args["A"].dim() != 3:
        match = r"^A: expected a tensor of shape \(B, J, m\), got \(2, 2\)"
    elif args["A"].shape[1:] == (1, 2):
        match = r"^b: expected shape \(2, 1\), got \(2, 2\)"
    elif args["A"].shape[1:] == (2, 4):
        args["mu0"] = torch.zeros(2)
        match = r"^mu0: expected shape \(4,\) or \(2, 4\), got \(2,\)"
    with pytest.raises(ValueError, match=match):
        solve_safe_distribution(args["A"], args["b"], args["mu0"], args["P0"], backend=BK, **kwargs)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(form="chance"), r"^form: must be one of"),
        (dict(norm="nuc"), r"^norm: must be one of"),
        (dict(backend="osqp"), r"^backend: must be one of"),
        (dict(backend="native", norm="spectral"), r"^norm: backend='native' supports norm='fro' only"),
        (dict(c=1.0, delta=0.7), r"^delta: expected a float in \(0, 0.5\), got 0.7"),  # validated even with c
        (dict(slack_penalty=-1.0), r"^slack_penalty: expected a finite float > 0, got -1.0"),
    ],
)
def test_solve_safe_distribution_option_errors(kwargs, match):
    A, b = _inputs()
    kwargs.setdefault("backend", BK)
    with pytest.raises(ValueError, match=match):
        solve_safe_distribution(A, b, **kwargs)


def test_chance_constant():
    # Phi(c) = 1 - delta, checked through the complementary error function.
    for delta in (0.002, 0.05, 0.3):
        c = chance_constant(delta)
        assert 0.5 * math.erfc(c / math.sqrt(2.0)) == pytest.approx(delta, rel=1e-12)
    assert chance_constant(0.002) == pytest.approx(2.878161739, abs=1e-9)


# --------------------------------------------------------------------------------------------------
# Broadcasting, dtypes, caching


def test_default_mu0_P0_are_zero_and_identity(layer):
    A, b = _inputs()
    default = layer(A, b)
    explicit = layer(A, b, torch.zeros(B, m, dtype=A.dtype), torch.eye(m, dtype=A.dtype).expand(B, m, m).clone())
    for x, y in zip((default.mean, default.scale, default.slack), (explicit.mean, explicit.scale, explicit.slack)):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-9)
    # SOLVED unless SCS stops short on a problem on this machine (INACCURATE: see ``scs_converges``)
    ok = scs_converges(layer.solver, A, b, torch.zeros(B, m, dtype=A.dtype), torch.eye(m, dtype=A.dtype).expand(B, m, m), default_c(B))
    assert default.status.tolist() == [Status.SOLVED if k else Status.INACCURATE for k in ok.tolist()]


def test_unbatched_mu0_P0_c_broadcast(layer):
    A, b = _inputs()
    mu0 = torch.tensor([0.1, -0.2], dtype=A.dtype)
    P0 = torch.tensor([[0.5, 0.1], [-0.05, 0.4]], dtype=A.dtype)
    one = layer(A, b, mu0, P0, 2.0)
    batched = layer(A, b, mu0.expand(B, m), P0.expand(B, m, m), torch.full((B,), 2.0, dtype=A.dtype))
    scalar_tensor = layer(A, b, mu0, P0, torch.tensor(2.0, dtype=A.dtype))
    for other in (batched, scalar_tensor):
        for x, y in zip((one.mean, one.scale, one.slack), (other.mean, other.scale, other.slack)):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-9)
    # and each batch row is the problem solved alone
    alone = layer(A[1:], b[1:], mu0, P0, 2.0)
    torch.testing.assert_close(one.mean[1:], alone.mean, rtol=0, atol=1e-8)
    # c = 2.0 differs from the default c(0.002) = 2.878, so c really is used
    assert not torch.allclose(one.scale, layer(A, b, mu0, P0).scale, atol=1e-3)


def test_float32_in_float32_out(layer):
    A, b = _inputs(torch.float32)
    sol = layer(A, b, torch.zeros(m), torch.eye(m))
    for t in (sol.mean, sol.scale, sol.slack):
        assert t.dtype == torch.float32
    assert sol.feasible.dtype == torch.bool and sol.status.dtype == torch.int64
    assert sol.mean.shape == (B, m) and sol.scale.shape == (B, m, m) and sol.slack.shape == (B, J)
    ref = layer(*_inputs(torch.float64))
    torch.testing.assert_close(sol.mean.double(), ref.mean, rtol=0, atol=1e-5)
    assert sol.sample(4).shape == (4, B, m) and sol.sample().shape == (B, m)


def test_layer_is_differentiable_end_to_end(layer):
    A, b = _inputs()
    A.requires_grad_(True)
    c = torch.tensor(2.878, dtype=A.dtype, requires_grad=True)
    sol = layer(A, b, c=c)
    sol.mean.sum().backward()
    assert A.grad is not None and torch.isfinite(A.grad).all() and c.grad is not None


def test_layer_cache_reuses_the_same_object():
    sd._LAYER_CACHE.clear()
    A, b = _inputs()
    solve_safe_distribution(A, b, backend=BK)
    solve_safe_distribution(A * 2, b, backend=BK, delta=0.01)
    assert len(sd._LAYER_CACHE) == 1
    (layer,) = sd._LAYER_CACHE.values()
    solve_safe_distribution(A, b, backend=BK, form="paper")
    assert len(sd._LAYER_CACHE) == 2 and sd._LAYER_CACHE[(m, J, "gaussian", "fro", 1e4, BK)] is layer
    assert sd._LAYER_CACHE[(m, J, "paper", "fro", 1e4, BK)].form == "paper"


def test_status_reports_infeasibility(layer):
    A, b = _inputs()
    b = b.clone()
    A = A.clone()
    A[1, 0] = 0.0  # "inside an obstacle": 0 >= b_j > 0 needs slack
    b[1, 0] = 0.3
    sol = layer(A, b)
    # SOLVED and INFEASIBLE where SCS converges, INACCURATE where it stops short on this machine (see
    # ``scs_converges``); a usable point of the second problem needs the slack 0.3 all the same: feasible to
    # 1e-6 (1 + |b_j|) and no dearer than the nominal point (objective 3000) plus 1e-6 (1 + 3000), so its
    # slacks are within 2.8e-6 of (0.3, 0)
    ok = scs_converges(layer.solver, A, b, torch.zeros(B, m, dtype=A.dtype), torch.eye(m, dtype=A.dtype).expand(B, m, m), default_c(B)).tolist()
    assert sol.status.tolist() == [Status.SOLVED if ok[0] else Status.INACCURATE, Status.INFEASIBLE if ok[1] else Status.INACCURATE]
    assert not sol.feasible[1]
    torch.testing.assert_close(sol.slack[1], torch.tensor([0.3, 0.0], dtype=A.dtype), rtol=0, atol=1e-6 if ok[1] else 2.8e-6)
    if ok[0]:
        assert sol.feasible[0]
        torch.testing.assert_close(sol.slack[0], torch.zeros(2, dtype=A.dtype), rtol=0, atol=1e-6)


@pytest.mark.parametrize("kwargs, match", [({"c": True}, r"c: expected a finite float > 0"), ({"slack_penalty": True}, r"slack_penalty: expected a finite float > 0")])
def test_bools_are_not_numbers(kwargs, match):
    A = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
    with pytest.raises(ValueError, match=match):
        solve_safe_distribution(A, torch.zeros(1, 1, dtype=torch.float64), **kwargs)
