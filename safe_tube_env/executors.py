"""Executor backends for the sweeps: a local process pool, a Dask cluster, a Ray cluster.

Every sweep of the project (``safe-tube bench nominal-vs-tube``, the noise and sensor benchmarks,
the RL seeds) hands its jobs to a :class:`concurrent.futures.Executor` made by
:func:`make_executor`:

* ``"process"`` (default): a :class:`~concurrent.futures.ProcessPoolExecutor` of spawned
  processes on this machine;
* ``"dask"``: a ``distributed.Client`` connected to ``address`` (a running scheduler, e.g.
  ``tcp://10.0.0.5:8786``) or to a new ``LocalCluster`` of ``workers`` single-threaded
  processes; the client's ``concurrent.futures`` view (``Client.get_executor``);
* ``"ray"``: ``ray.init(address=...)`` on a running cluster, or a local one with ``workers``
  CPUs, dashboard and usage statistics off; each job is a Ray task of one CPU.

The driver assigns every job (and so its seed) before submitting it, so a record depends only on
its job, never on which worker or backend ran it. A worker that dies (killed process, lost node)
loses only the jobs it was running: the executor returned here resubmits them (a new process pool
for ``"process"``; Dask and Ray reschedule them themselves first) up to
``BackendConfig.max_retries`` times. :func:`run_sweep` writes each record to a JSONL file the
moment it arrives, so a finished record is never lost and an interrupted sweep resumes.

An address that cannot be reached is refused within ``BackendConfig.connect_timeout_s`` with a
:class:`ConnectionError` that names it (a TCP probe first: Ray itself retries for minutes).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import socket
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

__all__ = [
    "BACKENDS",
    "BackendConfig",
    "add_backend_arguments",
    "backend_from_args",
    "make_executor",
    "map_unordered",
    "probe_address",
    "run_sweep",
]

BACKENDS: tuple[str, ...] = ("process", "dask", "ray")
"""Executor backends of :func:`make_executor`."""

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class BackendConfig:
    """Where the jobs of a sweep run.

    Attributes
    ----------
    backend : {"process", "dask", "ray"}
        Executor kind (module docstring).
    workers : int
        Local worker processes (``"process"``, and the local cluster that ``"dask"`` and
        ``"ray"`` start when ``address`` is None); ignored with an ``address``.
    address : str or None
        A running cluster: Dask scheduler address (``tcp://host:8786``) or Ray address
        (``host:6379``, ``ray://host:10001`` or ``"auto"``). None starts a local cluster.
    connect_timeout_s : float
        Time allowed to reach ``address``, s.
    max_retries : int
        How often one job is resubmitted after losing its worker.
    """

    backend: str = "process"
    workers: int = 1
    address: str | None = None
    connect_timeout_s: float = 20.0
    max_retries: int = 3

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.address is not None and self.backend == "process":
            raise ValueError("address is for the 'dask' and 'ray' backends, not 'process'")
        if not self.connect_timeout_s > 0:
            raise ValueError(f"connect_timeout_s must be > 0, got {self.connect_timeout_s}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")


def add_backend_arguments(ap: argparse.ArgumentParser) -> None:
    """Add ``--backend`` and ``--address`` to a sweep's parser (``--workers`` is its own)."""
    ap.add_argument(
        "--backend",
        default="process",
        choices=BACKENDS,
        help="where the jobs run: local processes (default), a Dask or a Ray cluster",
    )
    ap.add_argument(
        "--address",
        default=None,
        help="a running Dask scheduler (tcp://host:8786) or Ray cluster (host:6379, auto); "
        "default: start a local cluster of --workers processes",
    )


def backend_from_args(args: argparse.Namespace, workers: int | None = None) -> BackendConfig:
    """The :class:`BackendConfig` of parsed ``--backend/--address`` (and ``--workers``)."""
    n = int(workers if workers is not None else getattr(args, "workers", 1))
    return BackendConfig(backend=args.backend, workers=max(1, n), address=args.address)


# ----------------------------------------------------------------------------- connecting
def _host_port(address: str, default_port: int) -> tuple[str, int] | None:
    """``(host, port)`` of a ``[scheme://]host[:port]`` address (None: nothing to probe)."""
    if address == "auto" or address.startswith(("inproc://", "ucx://")):
        return None
    rest = address.split("://", 1)[-1].rstrip("/")
    if rest.startswith("["):  # [ipv6]:port
        host, _, port = rest[1:].partition("]")
        port = port.lstrip(":")
    else:
        host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not host:
        raise ValueError(f"cannot read a host in address {address!r} (expected host:port)")
    try:
        return host, int(port) if port else default_port
    except ValueError:
        raise ValueError(
            f"cannot read a port in address {address!r} (expected host:port)"
        ) from None


def probe_address(address: str, timeout_s: float, default_port: int) -> None:
    """Open (and close) a TCP connection to ``address``; raise a clear error if it fails.

    Raises
    ------
    ConnectionError
        Naming the address and the time waited, when nothing accepts a connection there.
    """
    hp = _host_port(address, default_port)
    if hp is None:
        return
    try:
        with socket.create_connection(hp, timeout=timeout_s):
            pass
    except OSError as exc:
        raise ConnectionError(
            f"cannot reach the cluster at {address!r} (TCP {hp[0]}:{hp[1]}, waited up to "
            f"{timeout_s:g} s): {exc}. Start the scheduler/head node first, or omit --address "
            "to start a local cluster."
        ) from exc


def _connect_dask(address: str, timeout_s: float) -> Any:
    """A ``distributed.Client`` on ``address``, or a ConnectionError after ``timeout_s``.

    The client is made in a separate thread: against a port that accepts TCP but never answers
    the Dask handshake, ``Client(timeout=...)`` alone waits forever.
    """
    import dask
    from distributed import Client

    out: dict[str, Any] = {}

    def connect() -> None:
        t = f"{timeout_s}s"
        try:
            with dask.config.set({"distributed.comm.timeouts.connect": t}):
                out["client"] = Client(address, timeout=t)
        except BaseException as exc:  # handed to the caller below
            out["error"] = exc

    th = threading.Thread(target=connect, daemon=True, name="dask-connect")
    th.start()
    th.join(timeout_s + 1.0)
    if "client" in out:
        return out["client"]
    why = f": {out['error']}" if "error" in out else " (no answer to the Dask handshake)"
    raise ConnectionError(
        f"cannot connect to the Dask scheduler at {address!r} within {timeout_s:g} s{why}"
    ) from out.get("error")


# ----------------------------------------------------------------------------- executors
class RayExecutor(cf.Executor):
    """``concurrent.futures`` view of Ray tasks: ``submit`` runs ``fn`` as a one-CPU task.

    Ray reruns a task whose worker died up to ``max_retries`` times by itself.
    """

    def __init__(self, max_retries: int) -> None:
        self._max_retries = max_retries
        self._remote: dict[Any, Any] = {}
        self._shutdown = False

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> cf.Future[T]:
        """Run ``fn(*args, **kwargs)`` as a Ray task; the future resolves to its value."""
        import ray

        if self._shutdown:
            raise RuntimeError("cannot schedule new futures after shutdown")
        remote = self._remote.get(fn)
        if remote is None:
            remote = ray.remote(num_cpus=1, max_retries=self._max_retries)(fn)
            self._remote[fn] = remote
        fut: cf.Future[T] = remote.remote(*args, **kwargs).future()
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Refuse further submissions (the Ray connection is closed by :func:`make_executor`)."""
        self._shutdown = True


def _lost_worker_errors(backend: str) -> tuple[type[BaseException], ...]:
    """Exception types that mean "the worker died", not "the job failed"."""
    if backend == "process":
        return (BrokenProcessPool,)
    if backend == "dask":
        from distributed.scheduler import KilledWorker

        return (KilledWorker,)
    import ray.exceptions as rex

    return (
        rex.WorkerCrashedError,
        rex.NodeDiedError,
        rex.LocalRayletDiedError,
        rex.ObjectLostError,
    )


class _ResubmittingExecutor(cf.Executor):
    """Wraps an executor; resubmits a job whose worker died (a new inner pool if it broke).

    A job is resubmitted at most ``max_retries`` times; after that its future carries the
    last worker-loss error. Errors raised by the job itself are passed through unchanged.
    """

    def __init__(
        self,
        factory: Callable[[], cf.Executor],
        lost: tuple[type[BaseException], ...],
        max_retries: int,
        renew_on_loss: bool,
    ) -> None:
        self._factory = factory
        self._inner = factory()
        self._generation = 0
        self._lost = lost
        self._max_retries = max_retries
        self._renew = renew_on_loss
        self._lock = threading.Lock()
        # resubmissions run here, not in the (possibly dying) inner executor's threads
        self._retrier = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="resubmit")
        self._closed = False
        self.resubmitted = 0
        """Number of job resubmissions after a worker loss (for reports and tests)."""

    def _renew_inner(self, generation: int) -> None:
        with self._lock:
            if generation != self._generation or self._closed:
                return  # another job already replaced the broken pool
            old = self._inner
            self._inner = self._factory()
            self._generation += 1
        old.shutdown(wait=False, cancel_futures=True)

    def _dispatch(
        self, outer: cf.Future[Any], fn: Callable[..., Any], args: Any, kwargs: Any, attempt: int
    ) -> None:
        while True:
            with self._lock:
                inner, gen = self._inner, self._generation
            try:
                fut = inner.submit(fn, *args, **kwargs)
                break
            except (BrokenProcessPool, RuntimeError) as exc:
                # a broken pool is replaced; a pool shut down because another job replaced it
                # meanwhile ("cannot schedule new futures") is retried on the new one
                if self._closed:
                    outer.set_exception(exc)
                    return
                if isinstance(exc, BrokenProcessPool) and self._renew:
                    self._renew_inner(gen)
                    continue
                with self._lock:
                    replaced = gen != self._generation
                if not replaced:
                    outer.set_exception(exc)
                    return

        def done(f: cf.Future[Any]) -> None:
            exc = f.exception() if not f.cancelled() else cf.CancelledError()
            if exc is None:
                outer.set_result(f.result())
            elif isinstance(exc, self._lost) and attempt < self._max_retries and not self._closed:
                self.resubmitted += 1
                if self._renew:
                    self._retrier.submit(self._renew_inner, gen)
                self._retrier.submit(self._dispatch, outer, fn, args, kwargs, attempt + 1)
            else:
                outer.set_exception(exc)

        fut.add_done_callback(done)

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> cf.Future[T]:
        """Submit ``fn(*args, **kwargs)``; the future survives the loss of its worker."""
        if self._closed:
            raise RuntimeError("cannot schedule new futures after shutdown")
        outer: cf.Future[T] = cf.Future()
        outer.set_running_or_notify_cancel()
        self._dispatch(outer, fn, args, kwargs, 0)
        return outer

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Shut down the inner executor and the resubmission thread."""
        self._closed = True
        self._retrier.shutdown(wait=wait)
        with self._lock:
            inner = self._inner
        if isinstance(inner, cf.ProcessPoolExecutor):
            inner.shutdown(wait=wait, cancel_futures=cancel_futures)
        else:  # Dask's ClientExecutor takes no cancel_futures (wait=False cancels)
            inner.shutdown(wait=wait)


@contextmanager
def make_executor(
    config: BackendConfig, initializer: Callable[[], Any] | None = None
) -> Iterator[cf.Executor]:
    """An executor of the configured backend, closed (cluster stopped if started) on exit.

    Parameters
    ----------
    config : BackendConfig
        Backend, workers, cluster address.
    initializer : callable, optional
        Run once in each local worker process before its first job (``"process"`` only; on
        Dask and Ray, code that must run first belongs at the start of the job).

    Yields
    ------
    concurrent.futures.Executor
        ``submit`` returns a :class:`concurrent.futures.Future`; a job whose worker died is
        resubmitted (at most ``config.max_retries`` times).

    Raises
    ------
    ConnectionError
        If ``config.address`` cannot be reached within ``config.connect_timeout_s``.
    ImportError
        If the backend's package is missing (names the extra to install).
    """
    lost = _lost_worker_errors(config.backend) if config.backend == "process" else None
    if config.backend == "process":
        ctx = mp.get_context("spawn")

        def factory() -> cf.Executor:
            return cf.ProcessPoolExecutor(config.workers, mp_context=ctx, initializer=initializer)

        ex = _ResubmittingExecutor(factory, lost or (), config.max_retries, renew_on_loss=True)
        try:
            yield ex
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        return
    if config.backend == "dask":
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise ImportError(
                "the dask backend needs the 'dask' extra: pip install 'safe_tube_env[dask]'"
            ) from exc
        cluster = None
        if config.address is not None:
            probe_address(config.address, config.connect_timeout_s, default_port=8786)
            client = _connect_dask(config.address, config.connect_timeout_s)
        else:
            cluster = LocalCluster(
                n_workers=config.workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
            client = Client(cluster)
        inner = client.get_executor(pure=False)
        ex = _ResubmittingExecutor(
            lambda: inner, _lost_worker_errors("dask"), config.max_retries, renew_on_loss=False
        )
        try:
            yield ex
        finally:
            ex.shutdown(wait=False, cancel_futures=True)
            client.close()
            if cluster is not None:
                cluster.close()
        return
    # ray
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            "the ray backend needs the 'ray' extra: pip install 'safe_tube_env[ray]'"
        ) from exc
    env_vars = {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
    if config.address is not None:
        probe_address(config.address, config.connect_timeout_s, default_port=6379)
        ray.init(
            address=config.address,
            runtime_env={"env_vars": env_vars},
            log_to_driver=True,
        )
    else:
        for attempt in range(2):
            try:
                ray.init(
                    num_cpus=config.workers,
                    include_dashboard=False,
                    runtime_env={"env_vars": env_vars},
                )
                break
            except Exception as exc:
                # Ray waits a fixed 30 s for its local raylet; on a loaded machine it can
                # take longer: start over once
                if attempt or "timed out during startup" not in str(exc):
                    raise
                ray.shutdown()
    ex = _ResubmittingExecutor(
        lambda: RayExecutor(config.max_retries),
        _lost_worker_errors("ray"),
        config.max_retries,
        renew_on_loss=False,
    )
    try:
        yield ex
    finally:
        ex.shutdown(wait=False, cancel_futures=True)
        ray.shutdown()


def map_unordered(
    ex: cf.Executor, fn: Callable[[T], R], jobs: Iterable[T], window: int | None = None
) -> Iterator[tuple[T, R]]:
    """Yield ``(job, fn(job))`` for every job as each finishes (completion order).

    ``window``: at most this many jobs submitted and not yet finished (None: all at once).
    A local process pool that breaks fails every job it holds, so a window keeps the jobs
    that spend a retry on a broken pool to the ones that were (nearly) running.
    """
    todo = iter(jobs)
    pending: dict[cf.Future[R], T] = {}

    def fill() -> None:
        while window is None or len(pending) < window:
            try:
                j = next(todo)
            except StopIteration:
                return
            pending[ex.submit(fn, j)] = j

    fill()
    while pending:
        done, _ = cf.wait(list(pending), return_when=cf.FIRST_COMPLETED)
        for fut in done:
            job = pending.pop(fut)
            yield job, fut.result()
        fill()


# ----------------------------------------------------------------------------- sweeps
def load_jsonl(path: Path) -> list[dict[str, Any]]:
    """Records of a JSONL file (a truncated last line is skipped; no file: no records)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def run_sweep(
    fn: Callable[[dict[str, Any]], dict[str, Any]],
    jobs: list[dict[str, Any]],
    path: Path,
    key: Callable[[dict[str, Any]], Any],
    config: BackendConfig,
    code: str,
    initializer: Callable[[], Any] | None = None,
    desc: str = "episodes",
) -> list[dict[str, Any]]:
    """Run the jobs not yet in the JSONL file ``path``; append each record as it arrives.

    Parameters
    ----------
    fn : callable
        Job -> record (JSON-serializable, with a ``"code"`` entry: the sources it ran).
    jobs : list of dict
        The sweep, seeds included (assigned here, by the driver).
    path : Path
        Resumable JSONL file of records.
    key : callable
        What makes a record the record of a job (``key(record) == key(job)``).
    config : BackendConfig
        Where the jobs run.
    code : str
        Fingerprint of the current sources: records made by other sources are moved to
        ``<path>.stale`` and their jobs rerun.
    initializer : callable, optional
        Per-process initializer (``"process"`` backend).
    desc : str
        Progress bar label.

    Returns
    -------
    list of dict
        Every record in ``path`` after the run.
    """
    from tqdm import tqdm

    old = load_jsonl(path)
    current = [r for r in old if r.get("code") == code]
    if len(current) < len(old):
        stale = path.with_name(path.name + ".stale")
        with stale.open("a") as fh:
            for r in old:
                if r.get("code") != code:
                    fh.write(json.dumps(r) + "\n")
        path.write_text("".join(json.dumps(r) + "\n" for r in current))
    done = {key(r) for r in current}
    todo = [j for j in jobs if key(j) not in done]
    path.parent.mkdir(parents=True, exist_ok=True)
    if todo:
        with make_executor(config, initializer) as ex, path.open("a") as fh:
            window = 2 * config.workers if config.backend == "process" else None
            it = map_unordered(ex, fn, todo, window)
            for _, rec in tqdm(it, total=len(todo), desc=f"{desc} ({config.backend})", unit="ep"):
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
    return load_jsonl(path)
