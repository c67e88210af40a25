"""Per-log work over a process pool: one bad log never spoils the others."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from exelmap.errors import UsageError


@dataclass
class LogResult:
    """Outcome for one log: status "ok", "skipped" (already done with this config) or "failed".

    Args:
        log_id: the log.
        split: its split, if known.
        status: "ok", "skipped" or "failed".
        reason: for "failed", one line naming log, file and field.
        counts: what was written (frames, elements, ...).
        warnings: one line per recoverable problem.
        seconds: wall time spent on the log.
        records: rows the stage collects from all logs into one file (synth: changes and the TbV report).
        shards: SHA-256 of each shard written (or kept), by folder name ("maps", "frames"), for the manifest.
        extra: other per-log facts for the manifest (prepare: the root the log came from, whether it has images).
    """

    log_id: str
    split: str | None
    status: str
    reason: str | None = None
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    records: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    shards: dict[str, str] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunSummary:
    """What a per-log stage did: one result per log."""

    out: Path
    results: list[LogResult]
    seconds: float

    @property
    def failed(self) -> list[LogResult]:
        return [r for r in self.results if r.status == "failed"]

    def total(self, key: str) -> int:
        """Sum of a count over the logs that were not failed."""
        return sum(r.counts.get(key, 0) for r in self.results if r.status != "failed")

    def collected(self, key: str) -> list[dict[str, Any]]:
        """The `records[key]` rows of all logs, in log order."""
        return [row for r in self.results for row in r.records.get(key, [])]


def _safe(fn: Callable[..., LogResult], log_id: str, split: str | None, args: tuple) -> LogResult:
    try:
        return fn(*args)
    except Exception as e:  # a bug, not bad data (that is a "failed" result already): still isolate the log
        return LogResult(log_id, split, "failed", reason=f"log {log_id}: internal error: {type(e).__name__}: {e}")


def die_with_parent(parent: int) -> None:
    """Pool worker start-up: on Linux, ask the kernel to kill this worker when its parent dies (even by SIGKILL),
    so a killed run leaves no orphans; elsewhere, nothing."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def check_executor(workers: int, executor: str) -> None:
    """Raise `UsageError` for a worker count below 1 or an unknown executor (before anything is written)."""
    if workers < 1:
        raise UsageError(f"workers must be at least 1, got {workers}")
    if executor not in ("local", "ray"):
        raise UsageError(f"unknown executor {executor!r} (local or ray)")


def map_logs(
    fn: Callable[..., LogResult],
    jobs: Sequence[tuple[str, str | None, tuple[Any, ...]]],
    workers: int = 1,
    desc: str = "logs",
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> list[LogResult]:
    """Run `fn(*args)` for each `(log_id, split, args)` job; results sorted by log id.

    Args:
        executor: "local" (the current process, or a pool of `workers` processes) or "ray" (one Ray task per
            log; each writes its shards itself, on a filesystem all nodes share).
        ray_address: the Ray cluster to join (None: start a local instance with `workers` CPUs).
    """
    check_executor(workers, executor)
    if executor == "ray":
        return _map_logs_ray(fn, jobs, workers, desc, progress, ray_address)
    results: list[LogResult] = []
    bar = tqdm(total=len(jobs), desc=desc, unit="log", disable=not progress)
    if workers <= 1 or len(jobs) <= 1:
        for log_id, split, args in jobs:
            results.append(_safe(fn, log_id, split, args))
            bar.update()
    else:
        with ProcessPoolExecutor(
            max_workers=min(workers, len(jobs), os.cpu_count() or 1),
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        ) as pool:
            futures = [pool.submit(_safe, fn, log_id, split, args) for log_id, split, args in jobs]
            for future in as_completed(futures):
                results.append(future.result())
                bar.update()
    bar.close()
    return sorted(results, key=lambda r: r.log_id)


def _map_logs_ray(
    fn: Callable[..., LogResult],
    jobs: Sequence[tuple[str, str | None, tuple[Any, ...]]],
    workers: int,
    desc: str,
    progress: bool,
    address: str | None,
) -> list[LogResult]:
    try:
        import ray
    except ImportError:
        raise UsageError("the ray executor needs Ray: pip install 'exelmap[ray]'") from None
    started = not ray.is_initialized()
    if started:
        options: dict[str, Any] = {"address": address} if address else {"num_cpus": max(1, workers)}
        ray.init(**options, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        task = ray.remote(_safe)
        pending = [task.remote(fn, log_id, split, args) for log_id, split, args in jobs]
        results: list[LogResult] = []
        with tqdm(total=len(jobs), desc=f"{desc} (ray)", unit="log", disable=not progress) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                results += ray.get(done)
                bar.update(len(done))
    finally:
        if started:
            ray.shutdown()
    return sorted(results, key=lambda r: r.log_id)
