"""Executor backends: the same records on a process pool, a local Dask and a local Ray cluster.

The truth is the episodes run one after the other in this process (``run_episode``, no executor):
every backend must return exactly those records, timing fields aside, even when one of its worker
processes is killed in the middle of the sweep (its episode is then rerun elsewhere), and the
records written before the kill stay in the JSONL file. An address where no cluster listens is
refused with a ConnectionError that names it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest

from safe_tube_env.evaluation import _key, code_fingerprint, run_episode, run_jobs
from safe_tube_env.executors import (
    BackendConfig,
    add_backend_arguments,
    backend_from_args,
    make_executor,
    probe_address,
)

TIMING_FIELDS = ("wall_s", "timing_ms", "timing_p99_ms", "step_ms")
"""Record fields that measure time (they differ between any two runs)."""

JOBS: list[dict[str, Any]] = [
    {"scenario": scen, "noise": "paper", "controller": ctrl, "seed": 1000 + i, "max_steps": 20}
    for scen in ("intersection", "overtake")
    for ctrl in ("nominal", "tube")
    for i in range(1)
]
"""Four short episodes (20 steps): every worker is still busy when the first record arrives."""


def _without_timing(rec: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in rec.items() if k not in TIMING_FIELDS}


@pytest.fixture(scope="module")
def serial_records() -> dict[Any, dict[str, Any]]:
    """The truth: every job run in this process, in order, without an executor."""
    out = {}
    for job in JOBS:
        rec = json.loads(json.dumps(run_episode(job)))  # as read back from the JSONL file
        out[_key(rec)] = _without_timing(rec)
    return out


def _worker_processes(backend: str) -> list[psutil.Process]:
    """This test's worker processes of ``backend`` (descendants of the pytest process)."""
    me = psutil.Process()
    out = []
    for p in me.children(recursive=True):
        try:
            cmd = " ".join(p.cmdline())
            name = p.name()
        except psutil.Error:
            continue
        if backend == "ray":
            if "ray::run_episode" in name or cmd.startswith("ray::run_episode"):
                out.append(p)
        elif "multiprocessing" in cmd and "resource_tracker" not in cmd:
            out.append(p)
    return out


def _kill_a_worker(backend: str, path: Path, deadline_s: float = 180.0) -> int:
    """Wait for the first record in ``path``, then SIGKILL a worker process; its pid.

    With four jobs on two workers, three are still to run when the first record arrives, so
    both workers hold a job then; on Ray the victim is a process running an episode (its
    title is ``ray::run_episode``), not one of Ray's own processes.
    """
    t_end = time.monotonic() + deadline_s
    while time.monotonic() < t_end:
        if path.exists() and path.read_text().count("\n") >= 1:
            procs = _worker_processes(backend)
            if procs:
                os.kill(procs[0].pid, signal.SIGKILL)
                return int(procs[0].pid)
        time.sleep(0.02)
    raise AssertionError("no record arrived, or no worker process found")


@pytest.mark.timeout(240)
@pytest.mark.parametrize("backend", ["process", "dask", "ray"])
def test_backend_gives_the_serial_records_and_survives_a_killed_worker(
    backend: str, tmp_path: Path, serial_records: dict[Any, dict[str, Any]]
) -> None:
    path = tmp_path / "episodes.jsonl"
    cfg = BackendConfig(backend=backend, workers=2)
    result: dict[str, Any] = {}

    def sweep() -> None:
        try:
            result["records"] = run_jobs(JOBS, path, workers=2, backend=cfg)
        except BaseException as exc:  # reported by the main thread
            result["error"] = exc

    th = threading.Thread(target=sweep)
    th.start()
    try:
        killed = _kill_a_worker(backend, path)
        written_before = path.read_text().splitlines()
    finally:
        th.join()
    assert "error" not in result, result.get("error")
    lines = path.read_text().splitlines()
    # nothing written before the kill was lost, and every job has exactly one record
    assert lines[: len(written_before)] == written_before
    recs = [json.loads(line) for line in lines]
    assert sorted(_key(r) for r in recs) == sorted(serial_records)
    for r in recs:
        assert r["code"] == code_fingerprint()
        assert _without_timing(r) == serial_records[_key(r)], _key(r)
    assert all(len(r["step_ms"]) == r["steps"] for r in recs)
    assert not psutil.pid_exists(killed) or psutil.Process(killed).status() == "zombie"


def _closed_port() -> int:
    """A loopback port where nothing listens (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(30)
@pytest.mark.parametrize("backend", ["dask", "ray"])
def test_unreachable_address_is_a_clear_error(backend: str) -> None:
    addr = f"127.0.0.1:{_closed_port()}"
    if backend == "dask":
        addr = "tcp://" + addr
    cfg = BackendConfig(backend=backend, address=addr, connect_timeout_s=5.0)
    with pytest.raises(ConnectionError, match="cannot reach the cluster at"), make_executor(cfg):
        pass


@pytest.mark.timeout(30)
def test_dask_scheduler_that_never_answers_times_out_with_a_clear_error() -> None:
    """A port that accepts TCP but never speaks Dask: the client gives up after the timeout."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        addr = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        probe_address(addr, 2.0, default_port=8786)  # the TCP probe alone passes
        cfg = BackendConfig(backend="dask", address=addr, connect_timeout_s=2.0)
        with pytest.raises(ConnectionError, match="Dask scheduler"), make_executor(cfg):
            pass


def test_bad_backend_settings_name_the_choices() -> None:
    with pytest.raises(ValueError, match="process"):
        BackendConfig(backend="spark")
    with pytest.raises(ValueError, match="workers"):
        BackendConfig(workers=0)
    with pytest.raises(ValueError, match="address"):
        BackendConfig(backend="process", address="tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="port"):
        probe_address("tcp://127.0.0.1:notaport", 1.0, default_port=8786)
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=3)
    add_backend_arguments(ap)
    cfg = backend_from_args(ap.parse_args(["--backend", "dask"]))
    assert cfg == BackendConfig(backend="dask", workers=3)
    with pytest.raises(SystemExit):
        ap.parse_args(["--backend", "spark"])


def test_cli_bench_refuses_an_unknown_backend_naming_the_choices(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from safe_tube_env.cli import main

    with pytest.raises(SystemExit):
        main(["bench", "nominal-vs-tube", "--backend", "spark", "--no-figures"])
    err = capsys.readouterr().err
    assert "--backend" in err and "'process', 'dask', 'ray'" in err


def _record(seed: int, code: str, step_ms: list[float]) -> dict[str, Any]:
    return {
        "scenario": "curve",
        "noise": "paper",
        "controller": "tube",
        "seed": seed,
        "max_steps": len(step_ms),
        "steps": len(step_ms),
        "collision": False,
        "offroad": False,
        "min_gap": 5.0,
        "mean_speed": 3.0,
        "pass_time": None,
        "fallback_steps": 0,
        "infeasible_steps": 0,
        "containment": 1.0,
        "coverage": 1.0,
        "timing_ms": {"total": float(np.median(step_ms))},
        "timing_p99_ms": float(np.percentile(step_ms, 99)),
        "step_ms": step_ms,
        "code": code,
    }


def test_table_pools_the_steps_and_flags_rows_older_than_the_sources() -> None:
    from safe_tube_env.evaluation import summarize

    # one episode of steps 1..100 ms, one of 101..200 ms: pooled, the steps are 1..200, whose
    # median is 100.5, p99 (linear interpolation) 1 + 0.99 * 199 = 198.01 and max 200; the
    # median of the two per-episode p99s would be (99.01 + 199.01) / 2 = 149.01
    a = [float(v) for v in range(1, 101)]
    b = [float(v) for v in range(101, 201)]
    table = summarize(
        [_record(0, "aaaaaaaaaaaa", a), _record(1, "aaaaaaaaaaaa", b)], "aaaaaaaaaaaa"
    )
    row = next(line for line in table.splitlines() if line.startswith("| paper | tube |"))
    assert "| 100.50 | 198.01 | 200.00 | `aaaaaaaaaaaa` |" in row
    assert "149.01" not in row and "older" not in row
    old = summarize([_record(0, "bbbbbbbbbbbb", a)], "aaaaaaaaaaaa")
    row = next(line for line in old.splitlines() if line.startswith("| paper | tube |"))
    assert "`bbbbbbbbbbbb` (**older than the sources `aaaaaaaaaaaa`**)" in row
    # records without per-step times cannot be pooled: the table says nothing rather than a
    # median of per-episode p99s
    legacy = _record(0, "aaaaaaaaaaaa", a)
    del legacy["step_ms"]
    row = next(
        line for line in summarize([legacy], "aaaaaaaaaaaa").splitlines() if "| tube |" in line
    )
    assert "| - | - | - |" in row
