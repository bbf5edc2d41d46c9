"""Worker processes of collection, evaluation and training: one native thread each.

The worker pools run one process per core. Each process must then keep to one thread:
numpy's and Drake's OpenBLAS and the OpenMP runtimes (libgomp) otherwise start one
thread per core in every process, and two 2-thread processes on two cores run slower
together than one alone. Measured here (2 cores), a packing trial of MulSA (V+A): real-time
factor 1.64 alone; two at once, 0.75 each with the default pools and 1.55-1.58 each with
one thread per process.

They also keep numpy from asking the kernel for transparent huge pages
(:func:`no_numpy_huge_pages`), and run on gperftools' tcmalloc where the bootstrap installed
it (:func:`resolve_allocator`, ``LD_PRELOAD``): glibc's malloc took 14 % of a
demonstration's CPU (Drake's SAP solver and hydroelastic clipping allocate every step).
Measured side by side (benchmarks/bench_allocator.py), with it a packing demonstration took
0.76 times the CPU, a pouring one 0.91, a packing trial 0.91, a training epoch 0.89 (0.77 on
the study's pouring data), with bit-identical data, traces and weights.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import multiprocessing as mp
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

#: Environment variable that picks the worker processes' malloc: ``auto`` (default: the
#: bundled tcmalloc if installed, else the system's), ``system``, or a shared library's path.
ALLOCATOR_ENV = "MULSA_MALLOC"
#: The bootstrap's tcmalloc (scripts/fetch_tcmalloc.py), inside the environment.
BUNDLED_ALLOCATOR = Path(sys.prefix) / "lib" / "mulsa_native" / "libtcmalloc_minimal.so.4"


def resolve_allocator(value: str | None = None) -> Path | None:
    """The malloc library worker processes preload (None: the system's), from ``value`` or
    else ``$MULSA_MALLOC``: ``auto`` / unset (:data:`BUNDLED_ALLOCATOR` when it exists),
    ``system``, or the path of a shared library (which must exist)."""
    v = os.environ.get(ALLOCATOR_ENV, "auto") if value is None else value
    v = v.strip()
    if v in ("", "auto"):
        return BUNDLED_ALLOCATOR if BUNDLED_ALLOCATOR.is_file() else None
    if v == "system":
        return None
    p = Path(v).expanduser()
    if not p.is_file():
        raise ValueError(f"{ALLOCATOR_ENV}={v!r}: no such file; allowed: 'auto' (the bundled tcmalloc when "
                         "installed), 'system', or the path of a malloc shared library")
    return p.resolve()


def loaded_allocator() -> str | None:
    """The preloaded malloc library mapped into this process (a tcmalloc, jemalloc or
    mimalloc path), or None: it runs on glibc's malloc."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return None
    for line in maps.splitlines():
        fields = line.split(maxsplit=5)  # address perms offset dev inode [path]
        if len(fields) == 6 and any(k in Path(fields[5]).name for k in ("tcmalloc", "jemalloc", "mimalloc")):
            return fields[5]
    return None


def allocator_environ() -> dict:
    """A copy of this process's environment whose ``LD_PRELOAD`` starts with
    :func:`resolve_allocator`'s library, for the processes started with it."""
    out = dict(os.environ)
    lib = resolve_allocator()
    if lib is not None:
        rest = [p for p in out.get("LD_PRELOAD", "").split(":") if p and p != str(lib)]
        out["LD_PRELOAD"] = ":".join([str(lib)] + rest)
        # tcmalloc reports every allocation above 1 GiB on stderr unless told otherwise.
        out.setdefault("TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD", str(1 << 40))
    return out


@contextlib.contextmanager
def allocator_for_children():
    """While open, processes this one starts (multiprocessing's spawn execs a fresh
    interpreter with ``os.environ``) preload :func:`resolve_allocator`'s malloc; the
    environment is restored on exit."""
    saved = {k: os.environ.get(k) for k in ("LD_PRELOAD", "TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD")}
    os.environ.update({k: v for k, v in allocator_environ().items() if k in saved})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def worker_pool(workers: int):
    """The library's process pool: ``workers`` spawned processes, each set up by
    :func:`init_worker` and running on :func:`resolve_allocator`'s malloc (the pool starts
    its processes inside this block, whose environment preloads it)."""
    with allocator_for_children(), ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                                       initializer=init_worker) as pool:
        yield pool


def worker_allocator() -> str | None:
    """The malloc library a worker of :func:`worker_pool` has loaded (None: the system's),
    asked of a fresh one-worker pool."""
    with worker_pool(1) as pool:
        return pool.submit(loaded_allocator).result()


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
    # torchvision (the models' ResNet-18) pulls in triton, whose bundled LLVM segfaults on load
    # in a worker that has rendered a camera image already (seen when a worker that collected
    # demonstrations then trained): load it first, as a worker that evaluates did anyway.
    import numpy  # noqa: F401, PLC0415 - load its OpenBLAS before limiting the pools
    import torch  # noqa: PLC0415
    import torchvision  # noqa: F401, PLC0415
    from threadpoolctl import threadpool_limits  # noqa: PLC0415

    threadpool_limits(limits=1)
    torch.set_num_threads(1)
    logging.getLogger("drake").setLevel(logging.WARNING)


class JobSource(abc.ABC):
    """A stream of jobs for :func:`run_jobs`: collection episodes, training runs, trials.

    ``next_job()`` returns a job that can start now, as ``(function, args, tag)`` (the
    function and its arguments picklable for a spawned worker), or None when there is none
    yet: every job is running, or what comes next waits on another source or on running
    jobs' results. ``on_result(tag, result)`` receives each job's return value in the parent.
    ``finished`` says the source has nothing left to run or wait for; :func:`run_jobs` then sets
    ``ended`` (what a source that depends on this one waits for) and calls ``on_finish()`` once
    (the place to check the whole and report it). ``name`` labels its span."""

    name: str = "jobs"
    ended: bool = False  # set by run_jobs when it has seen the source finished (before on_finish)

    @abc.abstractmethod
    def next_job(self):
        """A job that can start now, ``(function, args, tag)``, or None."""

    @abc.abstractmethod
    def on_result(self, tag, result) -> None:
        """Takes the return value of the job tagged ``tag``."""

    @property
    @abc.abstractmethod
    def finished(self) -> bool:
        """Nothing left to run or to wait for."""

    def on_finish(self) -> None:  # noqa: B027 - optional hook, nothing to do by default
        """Called once by :func:`run_jobs` after ``finished``; by default nothing."""


def run_jobs(sources: list[JobSource], workers: int) -> dict[str, tuple[float, float]]:
    """Runs the ``sources``' jobs in one :func:`worker_pool` of ``workers`` processes, at most
    ``workers`` at a time. Whenever a worker is free it takes the next job of the first source,
    in the given order, that has one ready: later sources fill the cores an earlier one leaves
    idle while it waits on its last jobs (or on the source it depends on), so a study's stages
    overlap instead of waiting at each stage's end.

    Returns each source's span, (first job started, finished) in s from the call (a source with
    no jobs: the moment it was found finished). A job's exception propagates after the running
    jobs end; a source that waits on nothing and offers nothing is a bug and raises
    RuntimeError."""
    import time
    from concurrent.futures import FIRST_COMPLETED, wait

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    started: dict[int, float] = {}
    spans: dict[str, tuple[float, float]] = {}
    ended: set[int] = set()

    def close_finished() -> None:
        for i, s in enumerate(sources):
            if i not in ended and s.finished:
                ended.add(i)
                s.ended = True
                now = time.perf_counter() - t0
                spans[s.name] = (round(started.get(i, now), 1), round(now, 1))
                s.on_finish()

    close_finished()
    if len(ended) == len(sources):
        return spans
    inflight: dict = {}
    with worker_pool(workers) as pool:
        while True:
            while len(inflight) < workers:
                for i, s in enumerate(sources):
                    if i in ended:
                        continue
                    job = s.next_job()
                    if job is not None:
                        fn, args, tag = job
                        started.setdefault(i, time.perf_counter() - t0)
                        inflight[pool.submit(fn, *args)] = (i, tag)
                        break
                else:
                    break
            close_finished()
            if not inflight:
                if len(ended) == len(sources):
                    break
                waiting = [s.name for i, s in enumerate(sources) if i not in ended]
                raise RuntimeError(f"no job can start and none is running, but {waiting} are not finished")
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            for f in done:
                i, tag = inflight.pop(f)
                sources[i].on_result(tag, f.result())
            close_finished()
    return spans
