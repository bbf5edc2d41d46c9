"""Shared fixtures: built stations are reused across tests (building is cheap,
but a station can only be wired into one closed loop, so loops are cached)."""

from __future__ import annotations

import os

import pytest

from mulsa_drake.parallel import allocator_environ, init_worker

# pytest -n 2 runs two processes on two cores: one native thread each, as the library's
# own worker pools do (mulsa_drake.parallel).
init_worker()
# ... and on the same malloc: the test processes pytest-xdist starts after this (and every
# process they start) preload the bundled tcmalloc (MULSA_MALLOC picks another).
os.environ.update(allocator_environ())


@pytest.fixture(autouse=True)
def _collect_garbage_on_the_main_thread():
    """Finalise each test's unreachable Drake systems (stations, VTK renderers) on this
    thread: left for the next collection, they can be collected on a library's worker
    thread (zarr's I/O loop), where one test process aborted."""
    yield
    import gc

    gc.collect()


@pytest.fixture(autouse=True, scope="session")
def _torch_one_thread():
    """Tests use small tensors and run two at a time (pytest -n 2): one torch thread each."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture(scope="session")
def packing_scenario_factory():
    from mulsa_drake.config import Scenario

    def make(base: str = "hard_slanted", camera: bool = False, sensors: bool = False, **packing):
        """A packing scenario; camera, GelSight and microphone off unless asked for
        (the task's physics does not depend on them, and tests run faster)."""
        sc = Scenario()
        sc.packing.base = base
        sc.camera.enabled = camera
        sc.gelsight.enabled = sensors
        sc.microphone.enabled = sensors
        for k, v in packing.items():
            setattr(sc.packing, k, v)
        return sc.validate()

    return make
