"""Worker processes keep to one native thread (mulsa_drake.parallel)."""

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

from mulsa_drake.parallel import init_worker


def _pools() -> tuple[list[tuple[str, int]], int]:
    import pydrake.all  # noqa: F401 - Drake's own OpenBLAS / OpenMP, loaded after the limits
    import torch
    from threadpoolctl import threadpool_info

    return [(p["internal_api"], p["num_threads"]) for p in threadpool_info()], torch.get_num_threads()


def test_a_spawned_worker_runs_every_native_pool_on_one_thread():
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=init_worker) as pool:
        pools, torch_threads = pool.submit(_pools).result()
    assert torch_threads == 1
    assert {api for api, _ in pools} >= {"openblas", "openmp"}, pools
    assert all(n == 1 for _, n in pools), pools


def _huge_pages() -> tuple[bool, str | None]:
    import os

    import numpy as np

    setter = np._core.multiarray._set_madvise_hugepage
    was = setter(False)  # returns the setting it replaces
    return bool(was), os.environ.get("NUMPY_MADVISE_HUGEPAGE")


def test_a_spawned_worker_keeps_numpy_off_huge_pages(monkeypatch):
    """Workers allocate frames of 4 KiB pages: numpy's huge-page madvise made the kernel
    compact memory on first touch (mulsa_drake.parallel.no_numpy_huge_pages)."""
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)  # not inherited: the worker's own call
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=init_worker) as pool:
        was_on, env = pool.submit(_huge_pages).result()
    assert not was_on and env == "0"
