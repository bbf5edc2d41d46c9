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
