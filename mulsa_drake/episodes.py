"""Run episodes of a task from a Scenario: the library entry point the CLI uses."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from mulsa_drake.config import Scenario
from mulsa_drake.io import write_text_atomic
from mulsa_drake.station import Station, build_station
from mulsa_drake.tasks.common import EpisodeLoop, Outcome


def task_for(scenario: Scenario):
    """The task object (reset, end conditions, metrics) for ``scenario.task``."""
    if scenario.task == "packing":
        from mulsa_drake.tasks.packing import PackingTask

        return PackingTask(scenario)
    if scenario.task == "pouring":
        from mulsa_drake.tasks.pouring import PouringTask

        return PouringTask(scenario)
    raise ValueError(f"unknown task {scenario.task!r}; allowed: packing, pouring")


def expert_for(station: Station, **kw):
    """The scripted expert policy for the station's task and condition (``kw``: the
    task's expert settings)."""
    if station.scenario.task == "packing":
        from mulsa_drake.tasks.packing import make_expert

        return make_expert(station, **kw)
    if station.scenario.task == "pouring":
        from mulsa_drake.tasks.pouring import make_expert as make_pouring_expert

        return make_pouring_expert(station, **kw)
    raise ValueError(f"no expert for task {station.scenario.task!r}")


def start_meshcat():
    """Drake's Meshcat server (pydrake.geometry.Meshcat) on a free local port."""
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.port = 0  # any free port
    return Meshcat(params)


def run_expert_episode(
    scenario: Scenario, *, seed: int, meshcat: bool = False, replay: str | Path | None = None,
    tactile_video: str | Path | None = None, tactile_png: str | Path | None = None,
    audio: str | Path | None = None, spectrogram: str | Path | None = None,
    log: Callable[[str], None] | None = None, after_run: Callable | None = None,
) -> Outcome:
    """One scripted-expert episode; optionally live in Meshcat, saved as an HTML
    replay, and with the GelSight pads' images written as a video / PNG snapshot.
    ``after_run(meshcat, outcome)`` is called while the Meshcat server still runs
    (e.g. to keep the page open for replaying the recording)."""
    mc = start_meshcat() if (meshcat or replay) else None
    if mc is not None and meshcat and log:
        log(f"Meshcat is serving the live view at {mc.web_url()}")
    station = build_station(scenario, meshcat=mc)
    loop = EpisodeLoop(station, expert_for(station), task_for(scenario))
    if meshcat:
        loop.simulator.set_target_realtime_rate(1.0)
    observers = []
    tactile = None
    if tactile_video or tactile_png:
        from mulsa_drake.media import TactileRecorder

        tactile = TactileRecorder(station, video=tactile_video, png=tactile_png)
        observers.append((tactile.rate_hz, tactile))
    sound = None
    if audio or spectrogram:
        from mulsa_drake.media import AudioRecorder

        sound = AudioRecorder(station)
        observers.append((sound.rate_hz, sound))
    outcome = loop.run(seed, record_meshcat=mc is not None, observers=observers)
    files = []
    if replay is not None:
        files.append(write_text_atomic(replay, mc.StaticHtml()))
    if tactile is not None:
        files.extend(tactile.finish())
    if sound is not None and audio:
        files.append(sound.write_wav(audio))
    if sound is not None and spectrogram:
        files.append(sound.write_spectrogram(spectrogram, title=f"{scenario.task} {_condition(scenario)} seed {seed}"))
    outcome.info["files"] = [str(p) for p in files]
    if after_run is not None and mc is not None:
        after_run(mc, outcome)
    return outcome


def _condition(scenario: Scenario) -> str:
    if scenario.task == "pouring":
        return f"{scenario.pouring.initial_mass_g:g} g"
    return scenario.packing.base if scenario.task == "packing" else scenario.task
