"""Worker processes keep to one native thread (mulsa_drake.parallel)."""

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

from mulsa_drake.parallel import JobSource, init_worker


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


# ------------------------------------------------------------------ malloc
def test_worker_processes_run_with_tcmalloc():
    """The bootstrap installs gperftools' tcmalloc (scripts/fetch_tcmalloc.py) and every
    worker process preloads it; this process's environment is left as it was."""
    import os

    from mulsa_drake.parallel import BUNDLED_ALLOCATOR, loaded_allocator, worker_pool

    assert BUNDLED_ALLOCATOR.is_file(), "run scripts/bootstrap.sh: it installs the bundled tcmalloc"
    before = os.environ.get("LD_PRELOAD")
    with worker_pool(1) as pool:
        loaded = pool.submit(loaded_allocator).result()
    assert loaded == str(BUNDLED_ALLOCATOR)
    assert os.environ.get("LD_PRELOAD") == before


def test_malloc_system_and_a_bad_choice(monkeypatch):
    import pytest

    from mulsa_drake.parallel import loaded_allocator, resolve_allocator, worker_pool

    monkeypatch.setenv("MULSA_MALLOC", "system")
    monkeypatch.delenv("LD_PRELOAD", raising=False)  # the test process's own (conftest)
    with worker_pool(1) as pool:
        assert pool.submit(loaded_allocator).result() is None
    with pytest.raises(ValueError, match=r"MULSA_MALLOC='/no/such/libmalloc.so'.*allowed: 'auto'"):
        resolve_allocator("/no/such/libmalloc.so")
    monkeypatch.setenv("MULSA_MALLOC", "/no/such/libmalloc.so")
    with pytest.raises(ValueError, match="no such file"):
        with worker_pool(1):
            pass


def _episode_digest(malloc: str) -> tuple[str, str | None, float]:
    """A short packing demonstration, every sensor on, recorded in this (worker) process:
    the SHA-1 of all its arrays, the malloc it ran on, the left gel's peak contact force (N)."""
    import hashlib

    import numpy as np

    from mulsa_drake.config import Scenario
    from mulsa_drake.data.recorder import record_episode
    from mulsa_drake.parallel import loaded_allocator

    sc = Scenario()
    sc.packing.base = "left_flat"
    sc.packing.time_limit = 2.5
    sc.camera.width, sc.camera.height = 64, 48
    sc.gelsight.sensor.image_width, sc.gelsight.sensor.image_height = 80, 60
    sc.gelsight.sensor.pixel_size_mm = 0.3
    rec = record_episode(sc.validate(), seed=7)
    h = hashlib.sha1()
    for k in sorted(rec.arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(rec.arrays[k]).tobytes())
    force = np.linalg.norm(rec.arrays["observation.tactile.wrench_left"][:, 3:], axis=1)
    return h.hexdigest(), loaded_allocator(), float(np.max(force))


def test_an_episode_is_bit_identical_on_tcmalloc_and_the_system_malloc(monkeypatch):
    """The allocator changes the time, not one bit of the physics or the sensors."""
    from mulsa_drake.parallel import BUNDLED_ALLOCATOR, worker_pool

    runs = {}
    for malloc in ("system", "auto"):
        monkeypatch.setenv("MULSA_MALLOC", malloc)
        monkeypatch.delenv("LD_PRELOAD", raising=False)
        with worker_pool(1) as pool:
            runs[malloc] = pool.submit(_episode_digest, malloc).result()
    assert runs["system"][1] is None and runs["auto"][1] == str(BUNDLED_ALLOCATOR)
    assert runs["system"][2] > 1.0, "the gel should grip the peg"  # N
    assert runs["system"][0] == runs["auto"][0]


def test_the_command_line_restarts_on_tcmalloc():
    """``mulsa`` restarts itself once on the bundled malloc (one-process commands such as
    ``mulsa train`` gain as much as the workers); ``MULSA_MALLOC`` overrides it."""
    import json
    import os
    import subprocess
    import sys

    from mulsa_drake.parallel import BUNDLED_ALLOCATOR

    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "MULSA_MALLOC")}

    def mulsa_env(**extra):
        return subprocess.run([sys.executable, "-m", "mulsa_drake.cli", "env", "--json"], capture_output=True,
                              text=True, timeout=120, env={**env, **extra})

    out = mulsa_env()
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["malloc"] == info["worker_malloc"] == str(BUNDLED_ALLOCATOR)
    info = json.loads(mulsa_env(MULSA_MALLOC="system").stdout)
    assert info["malloc"] == info["worker_malloc"] == "system"
    bad = mulsa_env(MULSA_MALLOC="jemalloc")
    assert bad.returncode == 2 and "MULSA_MALLOC='jemalloc'" in bad.stderr and "allowed" in bad.stderr


# ------------------------------------------------------------------ one pool for every stage
def _nap(seconds: float) -> float:
    import time

    time.sleep(seconds)
    return seconds


class _Naps(JobSource):
    """A JobSource of sleeps, offered in order; ``after``: waits until that source has ended."""

    def __init__(self, name, naps, log, after=None):
        self.name, self.naps, self.log, self.after = name, list(naps), log, after
        self.running, self.results, self.finished_calls = 0, [], 0

    def next_job(self):
        if (self.after is not None and not self.after.ended) or not self.naps:
            return None
        self.running += 1
        tag = f"{self.name}{len(self.results) + self.running - 1}"
        self.log.append(tag)
        return _nap, (self.naps.pop(0),), tag

    def on_result(self, tag, result):
        self.running -= 1
        self.results.append((tag, result))

    @property
    def finished(self):
        return not self.naps and not self.running and (self.after is None or self.after.ended)

    def on_finish(self):
        self.finished_calls += 1


def test_one_pool_fills_the_cores_a_stage_leaves_idle():
    """run_jobs takes each next job from the first source with one ready: while A waits on its
    long last job, C (independent) runs; B waits until A has ended. Spans are reported."""
    from mulsa_drake.parallel import run_jobs

    order = []
    a = _Naps("a", [0.1, 2.5, 0.1], order)
    b = _Naps("b", [0.1], order, after=a)
    c = _Naps("c", [0.1, 0.1], order)
    spans = run_jobs([a, b, c], workers=2)
    assert order == ["a0", "a1", "a2", "c0", "c1", "b0"], order
    assert [s.finished_calls for s in (a, b, c)] == [1, 1, 1]
    assert sorted(r for _, r in a.results) == [0.1, 0.1, 2.5]
    assert spans["c"][1] <= spans["a"][1] <= spans["b"][0] < spans["b"][1]  # c inside a's tail, b after a


def test_run_jobs_refuses_a_source_that_can_never_start():
    import pytest

    from mulsa_drake.parallel import run_jobs

    never = _Naps("never", [0.1], [], after=_Naps("upstream", [0.1], []))  # upstream is not in the list
    with pytest.raises(RuntimeError, match=r"no job can start and none is running, but \['never'\]"):
        run_jobs([never], workers=1)
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        run_jobs([], workers=0)


def _import_torchvision() -> str:
    import torchvision

    return torchvision.__version__


def test_a_worker_that_rendered_can_load_the_models(tmp_path):
    """One pool runs demonstrations, then training, in the same processes: loading torchvision
    (and triton's LLVM) after a camera image was rendered segfaulted until init_worker loaded it
    first."""
    import sys

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from test_data import small_scenario

    from mulsa_drake.config import dump_scenario
    from mulsa_drake.data.collect import _run_one, scenario_for
    from mulsa_drake.data.store import Dataset
    from mulsa_drake.parallel import worker_pool

    sc = small_scenario(time_limit=0.5)
    Dataset.create_or_open(tmp_path / "ds", "packing", {})
    with worker_pool(1) as pool:
        r = pool.submit(_run_one, dump_scenario(scenario_for(sc, "hard_slanted")), 0, str(tmp_path / "ds"),
                        True).result()
        assert r["sim_time"] > 0.4
        assert pool.submit(_import_torchvision).result()
