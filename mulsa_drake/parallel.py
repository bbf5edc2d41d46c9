"""Worker processes of collection, evaluation and training: one native thread each.

The worker pools run one process per core. Each process must then keep to one thread:
numpy's and Drake's OpenBLAS and the OpenMP runtimes (libgomp) otherwise start one
thread per core in every process, and two 2-thread processes on two cores run slower
together than one alone. Measured here (2 cores), a packing trial of MulSA (V+A): real-time
factor 1.64 alone; two at once, 0.75 each with the default pools and 1.55-1.58 each with
one thread per process.
"""

from __future__ import annotations

import logging
import os

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def init_worker() -> None:
    """Initializer of a spawned worker process: one thread in every native thread pool
    (the pools loaded already through threadpoolctl, those loaded later through the
    environment) and in torch; Drake's log at WARNING."""
    for var in _THREAD_VARS:
        os.environ[var] = "1"
    import numpy  # noqa: F401, PLC0415 - load its OpenBLAS before limiting the pools
    import torch  # noqa: PLC0415
    from threadpoolctl import threadpool_limits  # noqa: PLC0415

    threadpool_limits(limits=1)
    torch.set_num_threads(1)
    logging.getLogger("drake").setLevel(logging.WARNING)
