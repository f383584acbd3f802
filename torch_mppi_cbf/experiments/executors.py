"""Executors: where a sweep's tasks run. Local worker processes by default; Ray for a cluster.

An executor is a re-entrant context manager (its workers live until the outermost ``with`` ends) with
``map_unordered(fn, items)``, yielding ``fn(item)`` as each finishes. ``fn`` and the items must be picklable by reference (the engine passes
:func:`torch_mppi_cbf.experiments.engine.execute` and plain-data tasks), so a worker only needs the
package installed. Every worker runs with one torch thread: a control step is many small tensor
operations, which extra threads slow down, and ``W`` workers share ``W`` cores.

* :class:`LocalExecutor`: ``workers`` spawned processes (one pool for the executor's lifetime);
  ``workers=1`` runs in the calling process.
* :class:`RayExecutor`: Ray tasks of one CPU each (the optional extra ``pip install
  torch_mppi_cbf[distributed]``). It connects to ``address`` (a running cluster, e.g. ``"auto"``) or
  starts a local instance, and shuts down on exit what it started. Records and tables are the same as
  with local workers.
"""

from __future__ import annotations

import multiprocessing
import signal
from typing import Any, Callable, Iterable, Iterator

import torch

__all__ = ["EXECUTORS", "LocalExecutor", "RayExecutor", "make_executor"]

EXECUTORS = ("local", "ray")


def _init_worker() -> None:
    torch.set_num_threads(1)  # W workers on W cores: no oversubscription
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (it terminates the pool)


class LocalExecutor:
    """Worker processes on this machine.

    Args:
        workers: number of processes (``1``: run in the calling process, with its thread setting).

    Raises:
        ValueError: a non-positive ``workers``.
    """

    name = "local"

    def __init__(self, workers: int = 2) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected a positive integer, got {workers!r}")
        self.workers = workers
        self._pool = None
        self._depth = 0

    def __enter__(self) -> LocalExecutor:
        self._depth += 1
        return self

    def __exit__(self, *exc) -> None:
        self._depth = max(0, self._depth - 1)
        if self._depth == 0 and self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for item in items:
                yield fn(item)
            return
        if self._pool is None:
            self._pool = multiprocessing.get_context("spawn").Pool(self.workers, initializer=_init_worker)
        yield from self._pool.imap_unordered(fn, items, chunksize=1)

    def describe(self) -> str:
        return f"{self.workers} local worker process(es)" if self.workers > 1 else "in process"


def _ray_call(fn: Callable[[Any], Any], item: Any) -> Any:
    torch.set_num_threads(1)
    return fn(item)


class RayExecutor:
    """Ray tasks, one CPU each (module docstring).

    Args:
        address: a running cluster's address (``"auto"``, ``"ray://host:10001"``); ``None`` starts a local
            instance (or uses the one this process already initialised).
        num_cpus: CPUs of a local instance (default: all).
        **init_kwargs: further arguments of ``ray.init`` (e.g. ``runtime_env``).

    Raises:
        ValueError: if ray is not installed (the ``[distributed]`` extra).
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, **init_kwargs: Any) -> None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("executor 'ray': ray is not installed; pip install 'torch_mppi_cbf[distributed]'") from None
        self.address, self.num_cpus, self.init_kwargs = address, num_cpus, init_kwargs
        self._started = False
        self._depth = 0

    def __enter__(self) -> RayExecutor:
        import ray

        self._depth += 1
        if self._depth == 1 and not ray.is_initialized():
            kwargs = {"include_dashboard": False, "log_to_driver": False, **self.init_kwargs}
            if self.address is None:
                kwargs["num_cpus"] = self.num_cpus
            ray.init(address=self.address, **kwargs)
            self._started = True
        return self

    def __exit__(self, *exc) -> None:
        import ray

        self._depth = max(0, self._depth - 1)
        if self._depth == 0 and self._started:
            ray.shutdown()
            self._started = False

    @property
    def workers(self) -> int:
        import ray

        return int(ray.cluster_resources().get("CPU", 1)) if ray.is_initialized() else (self.num_cpus or 1)

    def map_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        import ray

        remote = ray.remote(num_cpus=1)(_ray_call)
        pending = [remote.remote(fn, item) for item in items]
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                yield ray.get(ready[0])
        finally:
            for ref in pending:  # interrupted: do not leave the cluster busy
                ray.cancel(ref, force=True)

    def describe(self) -> str:
        return f"Ray ({'local instance' if self.address is None else self.address}, {self.workers} CPUs)"


def make_executor(name: str = "local", *, workers: int = 2, address: str | None = None):
    """The executor ``name`` (``"local"`` with ``workers`` processes, or ``"ray"`` at ``address`` with at most
    ``workers`` CPUs of a local instance).

    Raises:
        ValueError: an unknown name, a non-positive ``workers`` or ray missing.
    """
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected a positive integer, got {workers!r}")
        return RayExecutor(address, num_cpus=None if address is not None else workers)
    raise ValueError(f"executor: must be one of {sorted(EXECUTORS)}, got {name!r}")
