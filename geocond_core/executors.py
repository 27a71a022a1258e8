"""Where independent jobs run: in this process, a local process pool, or a Ray cluster.

One interface, :class:`Executor`, behind ``geocond dataset build`` (one job per scene) and the
scene-folder evaluation (one job per tuple)::

    with make_executor("ray", address="auto") as ex:        # or make_executor("local", workers=2)
        for index, result in ex.map_unordered(fn, items, TaskResources(num_gpus=1)):
            ...

* :class:`LocalExecutor`: ``workers <= 1`` runs the jobs one after the other in this process;
  more workers use a :class:`concurrent.futures.ProcessPoolExecutor` of *spawned* processes
  (:data:`POOL_START_METHOD`: a forked worker inherits OpenCV's thread pool from a parent that has run a
  multi-threaded ``cv2`` call and deadlocks in its first ``cv2.setNumThreads``).
* :class:`RayExecutor`: one Ray task per job, each requesting :class:`TaskResources`
  (``num_cpus``, and ``num_gpus`` when the job's backbone runs on a GPU, see
  :func:`backbone_resources`). With ``address=None`` it starts a private local Ray instance
  (``num_cpus`` = ``workers``) bound to 127.0.0.1, without the dashboard and with Ray's usage
  statistics off: nothing leaves the host; its workers run at the driver's priority (Ray's default
  is 15 nice levels lower). With an address (``"auto"``, ``"HOST:6379"``,
  ``"ray://HOST:10001"``) it joins that cluster; every node needs the same ``geocond`` install
  (the jobs import ``geocond_core``), no shared file system: results come back to the driver,
  which writes every file itself.

Jobs must be picklable module-level functions with picklable arguments and results (the local pool's
workers are spawned: a script that starts one needs the ``if __name__ == "__main__":`` guard). Results are
the same whatever the executor: a job's output depends only on its arguments (the table builder
derives every seed from the scene, not from the worker), and every job runs with the same thread
settings (:func:`job_thread_settings`), so ``local`` and ``ray`` builds write identical tables.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence, TypeVar

__all__ = ["EXECUTORS", "POOL_START_METHOD", "Executor", "LocalExecutor", "RayExecutor", "TaskResources",
           "backbone_resources", "job_thread_settings", "make_executor"]

EXECUTORS: tuple[str, ...] = ("local", "ray")
"""Names accepted by :func:`make_executor` (and the CLIs' ``--executor``)."""

POOL_START_METHOD = "spawn"
"""How :class:`LocalExecutor` starts its pool's processes. Not ``fork`` (Linux's default before Python 3.14):
a forked child holds a copy of the parent's OpenCV / OpenMP thread-pool state without its threads, and
once the parent has run a multi-threaded ``cv2`` call, the child's :func:`job_thread_settings` waits
forever on a condition variable of a thread it does not have (``geocond dataset build --workers 2``
hung so; ``tests/core/test_executors.py``). Spawned workers import the job's module afresh (about a
second each, once per pool)."""

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class TaskResources:
    """What one job asks the scheduler for: CPU cores and GPUs (fractions allowed on Ray)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0

    def __post_init__(self) -> None:
        if not (self.num_cpus >= 0 and self.num_gpus >= 0):
            raise ValueError(f"TaskResources: num_cpus and num_gpus must be >= 0, got {self.num_cpus}, {self.num_gpus}")


def backbone_resources(backbone: Any | None, num_cpus: float = 1.0) -> TaskResources:
    """Resources of a job that runs ``backbone`` (``None``: the classical CPU backbone).

    A backbone whose ``device`` attribute names CUDA (``"cuda"``, ``"cuda:1"``; the learned
    runners of :mod:`geocond_core.backbones`) asks for one GPU; every other one for none."""
    device = str(getattr(backbone, "device", "cpu") or "cpu").lower()
    return TaskResources(num_cpus=num_cpus, num_gpus=1.0 if device.startswith("cuda") else 0.0)


def job_thread_settings() -> None:
    """The thread settings every job runs with, in every executor (results do not depend on
    where a job ran): OpenCV single-threaded (the workers are the parallelism)."""
    import cv2

    cv2.setNumThreads(1)


def _call(fn: Callable[[T], R], item: T) -> R:
    job_thread_settings()
    return fn(item)


class Executor:
    """Runs ``fn(item)`` for every item; subclasses decide where. Use as a context manager."""

    name: str = "executor"

    def map_unordered(self, fn: Callable[[T], R], items: Sequence[T],
                      resources: TaskResources | None = None) -> Iterator[tuple[int, R]]:
        """``(index, fn(items[index]))`` pairs as jobs finish (any order). A job's exception is
        raised here, naming the job's index; jobs not yet finished are cancelled where possible."""
        raise NotImplementedError

    def map(self, fn: Callable[[T], R], items: Sequence[T], resources: TaskResources | None = None) -> list[R]:
        """``[fn(item) for item in items]``, in the order of ``items``."""
        out: list[Any] = [None] * len(items)
        for i, r in self.map_unordered(fn, items, resources):
            out[i] = r
        return out

    def close(self) -> None:
        """Release what the executor started (pool processes, a private Ray instance)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def describe(self) -> str:
        return self.name


class JobError(RuntimeError):
    """A job failed; the message names the job (its index) and the original error."""


class LocalExecutor(Executor):
    """``workers <= 1``: in this process, in order; otherwise a process pool of ``workers``.

    ``resources`` are not enforced (each process is one job at a time); a job that asks for a
    GPU gets whatever GPU its backbone finds."""

    name = "local"

    def __init__(self, workers: int = 1) -> None:
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers: expected a positive integer, got {workers!r}")
        self.workers = int(workers)

    def map_unordered(self, fn: Callable[[T], R], items: Sequence[T],
                      resources: TaskResources | None = None) -> Iterator[tuple[int, R]]:
        items = list(items)
        if self.workers <= 1 or len(items) <= 1:
            for i, item in enumerate(items):
                yield i, _call(fn, item)
            return
        with ProcessPoolExecutor(max_workers=min(self.workers, len(items)),
                                 mp_context=multiprocessing.get_context(POOL_START_METHOD)) as pool:
            pending = {pool.submit(_call, fn, item): i for i, item in enumerate(items)}
            try:
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in sorted(done, key=pending.__getitem__):
                        i = pending.pop(fut)
                        yield i, fut.result()
            finally:
                for fut in pending:
                    fut.cancel()

    def describe(self) -> str:
        return f"local ({self.workers} process{'es' if self.workers > 1 else ''})"


class RayExecutor(Executor):
    """One Ray task per job.

    Args:
        address: ``None`` starts a private local Ray instance (``workers`` CPUs, 127.0.0.1 only,
            no dashboard, no usage statistics); ``"auto"`` joins the cluster this machine is part
            of (``ray start --head`` / ``ray start --address``); ``"HOST:PORT"`` or
            ``"ray://HOST:PORT"`` a given one. When Ray is already initialised in this process
            (e.g. by a caller or a test), that instance is used as it is.
        workers: CPUs of a private local instance (ignored when joining a cluster).
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 2) -> None:
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers: expected a positive integer, got {workers!r}")
        # Ray's usage statistics stay off unless the user turned them on explicitly.
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address is None and "ray" not in sys.modules:
            # A private instance listens on the loopback address only (on Linux Ray otherwise
            # binds its servers to the host's routable address; this switch is its own).
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
            # Ray starts its workers 15 nice levels below the driver by default; a private instance
            # runs them at the driver's own priority, as the local process pool does.
            os.environ.setdefault("RAY_worker_niceness", "0")
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - ray is pinned in requirements.lock
            raise RuntimeError("executor 'ray' needs the `ray` package (pinned in requirements.lock; "
                               "scripts/setup.sh installs it)") from exc
        self._ray = ray
        self.address = address
        self._owns = False
        if not ray.is_initialized():
            if address is None:
                ray.init(num_cpus=int(workers), include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
                         configure_logging=False)
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
            self._owns = True
        self._remote: dict[Callable[..., Any], Any] = {}

    def map_unordered(self, fn: Callable[[T], R], items: Sequence[T],
                      resources: TaskResources | None = None) -> Iterator[tuple[int, R]]:
        ray = self._ray
        res = resources or TaskResources()
        remote = self._remote.get(fn)
        if remote is None:
            remote = self._remote[fn] = ray.remote(_call)
        task = remote.options(num_cpus=res.num_cpus, num_gpus=res.num_gpus, max_retries=0)
        fn_ref = ray.put(fn)
        refs = {task.remote(fn_ref, item): i for i, item in enumerate(items)}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    i = refs.pop(ref)
                    try:
                        value = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        raise JobError(f"ray job {i} failed: {exc}") from exc
                    yield i, value
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)

    def resources(self) -> dict[str, float]:
        """The cluster's total resources (``CPU``, ``GPU``, ...)."""
        return dict(self._ray.cluster_resources())

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False

    def describe(self) -> str:
        r = self.resources()
        where = "local instance" if self.address is None else f"cluster {self.address}"
        return f"ray ({where}: {r.get('CPU', 0):g} CPU, {r.get('GPU', 0):g} GPU)"


def make_executor(kind: str = "local", *, workers: int = 1, address: str | None = None) -> Executor:
    """``"local"`` (:class:`LocalExecutor` of ``workers``) or ``"ray"`` (:class:`RayExecutor`).

    ``address`` only applies to Ray; giving one with ``"local"`` is an error (it would be ignored)."""
    if kind == "local":
        if address is not None:
            raise ValueError("--address applies to --executor ray only")
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(address=address, workers=workers)
    raise ValueError(f"executor: expected one of {EXECUTORS}, got {kind!r}")


def add_executor_arguments(parser: Any, *, workers: int, what: str) -> None:
    """``--executor local|ray``, ``--address ADDR`` and ``--workers N`` on an argparse parser;
    ``what`` names the job unit in the help (``"scene"``, ``"tuple"``)."""
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help=f"where the per-{what} jobs run: local processes (default) or Ray, one task per {what}")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="Ray cluster to join ('auto', HOST:6379 or ray://HOST:10001; default: a private "
                             "local instance on 127.0.0.1); --executor ray only")
    parser.add_argument("--workers", type=int, default=workers,
                        help=f"local processes, or the CPUs of a private local Ray instance (default {workers})")


def executor_from_args(args: Any) -> Executor:
    """The :class:`Executor` that :func:`add_executor_arguments`' options ask for."""
    return make_executor(args.executor, workers=args.workers, address=args.address)
