"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import multiprocessing as mp
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any


def cpu_name() -> str:
    """The CPU model, for the record."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _child(queue: mp.Queue, fn: Callable[..., Any], args: tuple) -> None:
    queue.put(fn(*args))


def isolated(fn: Callable[..., Any], *args: object) -> Any:
    """`fn(*args)` in a fresh spawned process (so that its peak memory is its own); returns its result."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, fn, args))
    proc.start()
    result = queue.get()
    proc.join()
    return result
