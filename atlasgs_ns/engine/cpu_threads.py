"""How many threads torch uses when atlasgs runs on the CPU (`ATLASGS_CPU_THREADS`).

torch's intra-op pool defaults to one thread per core, and every parallel op waits at a barrier for all
of its threads. As soon as another process takes a core, each op waits for the thread that is not
running, so a shared machine slows training many times over. Leaving cores free keeps the slowdown proportional to the load instead.

Precedence: `ATLASGS_CPU_THREADS=N` if set; else `OMP_NUM_THREADS` if set (torch already read it, so
nothing is changed); else half the cores, at least 1. `python -m atlasgs_ns.engine.cpu_threads` prints the
count; scripts/demo.sh and scripts/test.sh export it as OMP_NUM_THREADS, so that open3d and the BLAS
use it too.
"""

from __future__ import annotations

import os
from typing import Mapping, Optional

ENV_VAR = "ATLASGS_CPU_THREADS"


def default_cpu_threads(cpu_count: Optional[int] = None) -> int:
    """Half the cores (at least 1): the other half absorbs other processes without stalling torch's barriers."""
    cores = cpu_count if cpu_count is not None else (os.cpu_count() or 1)
    return max(1, cores // 2)


def cpu_thread_count(environ: Mapping[str, str] = os.environ, cpu_count: Optional[int] = None) -> Optional[int]:
    """The thread count to set, or None to keep torch's (the user set OMP_NUM_THREADS)."""
    value = environ.get(ENV_VAR, "").strip()
    if value:
        try:
            threads = int(value)
        except ValueError:
            raise ValueError(f"{ENV_VAR}={value!r}: expected a positive whole number of threads") from None
        if threads < 1:
            raise ValueError(f"{ENV_VAR}={value!r}: expected a positive whole number of threads")
        return threads
    if environ.get("OMP_NUM_THREADS", "").strip():
        return None
    return default_cpu_threads(cpu_count)


def effective_cpu_threads(environ: Mapping[str, str] = os.environ, cpu_count: Optional[int] = None) -> int:
    """The count torch ends up with: cpu_thread_count, or OMP_NUM_THREADS where that leaves torch's."""
    threads = cpu_thread_count(environ, cpu_count)
    if threads is not None:
        return threads
    value = environ["OMP_NUM_THREADS"].strip()
    try:
        return max(1, int(value))
    except ValueError:
        raise ValueError(f"OMP_NUM_THREADS={value!r}: expected a positive whole number of threads") from None


def apply_cpu_threads(environ: Mapping[str, str] = os.environ) -> int:
    """Sets torch's intra-op thread count as documented above; returns the count torch uses now."""
    import torch

    threads = cpu_thread_count(environ)
    if threads is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


if __name__ == "__main__":  # `python -m atlasgs_ns.engine.cpu_threads`: the count, for scripts to export as OMP_NUM_THREADS
    print(effective_cpu_threads())
