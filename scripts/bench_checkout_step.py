"""ms per MPPI and MPPI-CBF call (K = 1000, T = 20, 3 circles, unicycle, limits (-1, -3)..(2, 3), float32, median
of 15) for the package found at a given checkout, so two checkouts are timed side by side in one shell loop.

Example:
    for t in 1 2; do for tree in OLD_CHECKOUT .; do python scripts/bench_checkout_step.py $tree $t; done; done
"""
import sys, time, json, torch
sys.path.insert(0, sys.argv[1]); [sys.meta_path.remove(f) for f in list(sys.meta_path) if 'editable' in repr(f).lower()]
threads = int(sys.argv[2]); torch.set_num_threads(threads)
import torch_mppi_cbf as P
from torch_mppi_cbf import MPPICBF, MPPI, CircleObstacles, GoalCost, Unicycle
obs = CircleObstacles([[2.2, 2.0], [1.0, 2.5], [3.0, 1.0]], [0.5, 0.4, 0.4])
out = {}
for name, kw in (("mppi", None), ("mppi-cbf", {}), ("mppi-cbf paper", {"objective": "paper"})):
    if kw is None:
        c = MPPI(Unicycle(), GoalCost([4.0, 4.0]), obs, num_samples=1000, horizon=20, seed=0)
    else:
        if "objective" in kw and not hasattr(P.MPPICBF, "spread_weight_of"): continue
        c = MPPICBF(Unicycle(), GoalCost([4.0, 4.0]), obs, num_samples=1000, horizon=20, seed=0, u_min=[-1, -3], u_max=[2, 3], **kw)
    x = torch.tensor([1.6, 1.6, 0.8])
    with torch.no_grad():
        for _ in range(3): c(x)
        ts = []
        for _ in range(15):
            t0 = time.perf_counter(); c(x); ts.append(time.perf_counter() - t0)
    ts.sort(); out[name] = round(1e3 * ts[len(ts) // 2], 2)
print(json.dumps({"tree": sys.argv[1], "threads": threads, **out}))
