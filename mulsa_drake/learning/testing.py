"""Tiny configurations and data for tests, benchmarks and smoke runs (seconds on a CPU)."""

from __future__ import annotations

from typing import Any

from mulsa_drake.learning.dataset import WindowConfig
from mulsa_drake.learning.episode import Episode, synthetic_episode
from mulsa_drake.learning.models import ModelConfig
from mulsa_drake.learning.train import TrainConfig, make_train_config

#: Window for tiny tests: frames resized to 36 x 27, crops 32 x 24 (audio stays 64 x 50).
TINY_WINDOW = dict(camera_resize_wh=(36, 27), camera_crop_wh=(32, 24),
                   tactile_resize_wh=(36, 27), tactile_crop_wh=(32, 24))
#: Model for tiny tests: D = 16, 4 heads, MLP (32, 32), LSTM 16.
TINY_MODEL = dict(feature_dim=16, num_heads=4, mlp_hidden=(32, 32), lstm_hidden=16)


def tiny_window(**kw: Any) -> WindowConfig:
    return WindowConfig(**{**TINY_WINDOW, **kw})


def tiny_model_config(method: str = "mulsa", modalities: str = "vat", task: str = "packing",
                      **kw: Any) -> ModelConfig:
    return ModelConfig.for_window(tiny_window(), method=method, modalities=modalities,
                                  task=task, **{**TINY_MODEL, **kw})


def tiny_train_config(method: str = "mulsa", modalities: str = "vat", **kw: Any) -> TrainConfig:
    """Tiny training config (1 thread: tiny models gain nothing from more, and OpenMP
    threads slow down badly when other processes share the cores)."""
    return make_train_config(method, modalities, **{**TINY_WINDOW, **TINY_MODEL,
                                                    "progress": False, "num_threads": 1, **kw})


def tiny_episodes(task: str = "packing", n: int = 4, duration_s: float = 4.0,
                  seed0: int = 0, **kw: Any) -> list[Episode]:
    """``n`` small synthetic episodes (camera/tactile 40 x 30, audio at 16 kHz)."""
    kw.setdefault("camera_wh", (40, 30))
    kw.setdefault("tactile_wh", (40, 30))
    return [synthetic_episode(task, seed0 + i, duration_s, **kw) for i in range(n)]
