"""Pinning a benchmark to one core of the machine after JAX has started in it."""

from __future__ import annotations

import os
import time


def pin_after_start(pid: int, core: int, timeout: float = 120.0) -> None:
    """Pin every thread of process `pid` to `core` once its JAX backend has started (XLA's
    CPU pool keeps the threads it started with: the sampler needs two, docs/posterior.md)."""
    tasks = f"/proc/{pid}/task"
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        try:
            names = [open(f"{tasks}/{t}/comm").read().strip() for t in os.listdir(tasks)]
        except OSError:
            names = []
        if "tf_XLAEigen" in names:
            for t in os.listdir(tasks):
                os.sched_setaffinity(int(t), {core})
            return
        time.sleep(0.2)
    raise RuntimeError(f"process {pid} did not start JAX in {timeout} s")
