"""Worker processes of collection, evaluation and training: one native thread each.

The worker pools run one process per core. Each process must then keep to one thread:
numpy's and Drake's OpenBLAS and the OpenMP runtimes (libgomp) otherwise start one
thread per core in every process, and two 2-thread processes on two cores run slower
together than one alone. Measured here (2 cores), a packing trial of MulSA (V+A): real-time
factor 1.64 alone; two at once, 0.75 each with the default pools and 1.55-1.58 each with
one thread per process.

They also keep numpy from asking the kernel for transparent huge pages
(:func:`no_numpy_huge_pages`).
"""

from __future__ import annotations

import logging
import os

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def no_numpy_huge_pages(off: bool = True) -> None:
    """Stops numpy from madvising transparent huge pages for its large (>= 4 MiB) arrays,
    in this process and in the processes it starts later (``NUMPY_MADVISE_HUGEPAGE=0``);
    ``off=False`` restores numpy's default (for benchmarks).

    Where the kernel compacts memory for madvised huge pages on first touch (THP
    ``defrag=madvise``, as on this project's VMs), a fresh 83 MB array, one side's
    tactile images of a 23 s demonstration, took 0.70 s to fill instead of 0.04 s
    with 4 KiB pages. Whole demonstrations gain less: in two processes at once, over two
    alternating rounds (benchmarks/bench_huge_pages.py), packing demonstrations took 0.922
    times as long and pouring ones 0.967 times. The data do not change.
    """
    os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0" if off else "1"
    import numpy  # noqa: PLC0415

    core = getattr(numpy, "_core", None) or numpy.core  # numpy 2 | 1.26
    setter = getattr(core.multiarray, "_set_madvise_hugepage", None)  # the switch behind the variable
    if setter is not None:
        setter(not off)


def init_worker() -> None:
    """Initializer of a spawned worker process: one thread in every native thread pool
    (the pools loaded already through threadpoolctl, those loaded later through the
    environment) and in torch; no huge pages for numpy (:func:`no_numpy_huge_pages`);
    Drake's log at WARNING."""
    for var in _THREAD_VARS:
        os.environ[var] = "1"
    no_numpy_huge_pages()
    import numpy  # noqa: F401, PLC0415 - load its OpenBLAS before limiting the pools
    import torch  # noqa: PLC0415
    from threadpoolctl import threadpool_limits  # noqa: PLC0415

    threadpool_limits(limits=1)
    torch.set_num_threads(1)
    logging.getLogger("drake").setLevel(logging.WARNING)
