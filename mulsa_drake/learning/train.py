"""Behaviour-cloning training loop (AdamW, cosine schedule, early stopping, resume).

``train(config, data, out_dir)`` writes into ``out_dir``:

* ``last.safetensors`` / ``last.json``: model + optimizer + training state after every
  epoch (atomic), what ``resume=True`` continues from. The epoch that finishes the run (the
  last of ``epochs``, or an early stop) writes it without the AdamW moments, which triple
  the checkpoint's size (three ResNet-18 encoders: 134 MB of weights, 403 MB with the
  moments) and would serve only to extend a finished run: such an extension
  (``resume=True`` with more ``epochs``) loads the weights and starts the moments afresh,
  as its longer cosine schedule already differs from the finished run's;
* ``best.safetensors`` / ``best.json``: the model of the epoch with the best validation
  accuracy (train accuracy when there is no validation split);
* ``metrics.csv`` (one row per epoch) and ``metrics.png`` (loss and accuracy curves).

Determinism: model initialisation uses ``seed``; each epoch reseeds torch from
(seed, epoch) and draws its data order and augmentation from numpy generators seeded
with (seed, epoch), so a run killed after epoch e and resumed gives the same metrics and
weights as an uninterrupted run (on the same device and thread count).

Learning rate: linear warm-up over ``warmup_steps`` then cosine from ``lr`` to
``lr * min_lr_ratio`` over all ``epochs * steps_per_epoch`` steps, set every step.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from mulsa_drake.learning.checkpoint import load_checkpoint, read_meta, save_checkpoint
from mulsa_drake.learning.dataset import WindowConfig, WindowDataset, split_by_episode
from mulsa_drake.learning.episode import TASKS, Episode
from mulsa_drake.learning.models import (
    METHODS,
    ModelConfig,
    PolicyNet,
    build_model,
    class_weights_from_counts,
    policy_loss,
)

DEVICES = ("auto", "cpu", "cuda")
METRIC_COLUMNS = ("epoch", "step", "lr", "train_loss", "train_acc", "val_loss", "val_acc",
                  "epoch_time_s", "train_samples_per_s")
# TrainConfig fields that may change when resuming.
_RESUME_MUTABLE = ("epochs", "device", "num_threads", "progress", "early_stopping_patience")


@dataclass(frozen=True)
class TrainConfig:
    """Training run configuration (paper defaults; see :func:`make_train_config`).

    Attributes:
        model: architecture (method, modalities, sizes...).
        window: window cutting / preprocessing; its crop and mel sizes must equal the
            model's input sizes.
        task: expected task; None infers it from the data (and sets ``model.task``).
        quick: informational flag set by the quick config.
        epochs, batch_size, lr, weight_decay: AdamW training.
        warmup_steps, min_lr_ratio: schedule (warm-up, then cosine to lr * min_lr_ratio).
        early_stopping_patience: epochs without a better validation accuracy before
            stopping (None: never).
        val_fraction: fraction of episodes (per condition) held out for validation.
        seed: everything random derives from it.
        device: "auto" (cuda if available), "cpu" or "cuda".
        num_threads: torch CPU threads (None: all cores available to the process).
        class_weighting: inverse-frequency class weights in the loss (authors' code).
        frame_sharing: frame-shared batches (each distinct frame encoded once per batch).
        chunk_len: run length of the frame-sharing sampler.
        aux_pose_weight: weight of the auxiliary pose MSE (if ``model.aux_pose_head``).
        aux_contact_weight: weight of the auxiliary contact cross-entropy (if
            ``model.aux_contact_head``).
        keyframe_weight: loss weight of the windows at the demonstrator's decisions
            (:func:`~mulsa_drake.learning.dataset.keyframe_mask`: an action axis changes
            and is held ``keyframe_hold`` ticks; that tick and ``keyframe_span`` - 1 after
            it); 1 weights every window alike.
        grad_clip_norm: clip the global gradient norm (None: no clipping).
        progress: show a tqdm progress bar.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    task: str | None = None
    quick: bool = False
    epochs: int = 60
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_steps: int = 0
    min_lr_ratio: float = 0.01
    early_stopping_patience: int | None = 10
    val_fraction: float = 0.2
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = None
    class_weighting: bool = False
    frame_sharing: bool = True
    chunk_len: int = 16
    aux_pose_weight: float = 1.0
    aux_contact_weight: float = 1.0
    keyframe_weight: float = 1.0
    keyframe_hold: int = 5
    keyframe_span: int = 3
    grad_clip_norm: float | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.task is not None and self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; expected one of {TASKS}")
        if self.device not in DEVICES and not str(self.device).startswith("cuda:"):
            raise ValueError(f"unknown device {self.device!r}; expected one of {DEVICES}")
        for name in ("epochs", "batch_size", "chunk_len", "keyframe_hold", "keyframe_span"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not self.keyframe_weight > 0:
            raise ValueError(f"keyframe_weight must be > 0 (1: off), got {self.keyframe_weight}")
        for name in ("aux_pose_weight", "aux_contact_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {self.num_threads}")
        m, w = self.model, self.window
        if m.n_obs != w.n_obs:
            raise ValueError(f"model.n_obs {m.n_obs} != window.n_obs {w.n_obs}")
        for mod, name in (("v", "vision_hw"), ("t", "tactile_hw"), ("a", "audio_hw")):
            if getattr(m, name) != w.input_shape(mod)[1:]:
                raise ValueError(f"model.{name} {getattr(m, name)} does not match the window's "
                                 f"(H, W) {w.input_shape(mod)[1:]} for modality {mod!r}")

    @property
    def method(self) -> str:
        return self.model.method

    @property
    def modalities(self) -> str:
        return self.model.modalities

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["model"] = self.model.to_dict()
        d["window"] = self.window.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrainConfig":
        d = dict(d)
        d["model"] = ModelConfig.from_dict(d["model"])
        d["window"] = WindowConfig.from_dict(d["window"])
        return cls(**d)


# The quick camera frames are resized straight to 64 x 48, with no random crop: the simulated
# camera never moves, so the object's position in the image is the alignment cue, and at about
# 5 mm per pixel a crop jitter of +-3 px would move it by +-15 mm, as far as the start offsets.
_QUICK_WINDOW = dict(camera_resize_wh=(64, 48), camera_crop_wh=(64, 48),
                     tactile_resize_wh=(70, 52), tactile_crop_wh=(64, 48))
_QUICK_MODEL = dict(feature_dim=64, mlp_hidden=(256, 256), lstm_hidden=64)
_QUICK_TRAIN = dict(epochs=8, lr=3e-4, early_stopping_patience=4)


def _field_defaults(cls) -> dict:
    """{field name: default} of a config dataclass's fields that have a plain default."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


_FIELD_DEFAULTS = _field_defaults(TrainConfig)
_NESTED_DEFAULTS = {"model": _field_defaults(ModelConfig), "window": _field_defaults(WindowConfig)}


def make_train_config(method: str = "mulsa", modalities: str = "vat", *, quick: bool = False,
                      **overrides: Any) -> TrainConfig:
    """Paper config (or the quick one), with any TrainConfig / ModelConfig / WindowConfig
    field overridden by keyword. The model's input sizes follow the window unless given.

    Quick config: camera frames resized to 64 x 48 (no crop jitter), tactile frames resized
    to 70 x 52 and cropped to 64 x 48, D = 64, MLP (256, 256),
    LSTM hidden 64, 8 epochs, lr 3e-4, patience 4. Audio stays 64 x 50.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    model_fields = {f.name for f in dataclasses.fields(ModelConfig)}
    window_fields = {f.name for f in dataclasses.fields(WindowConfig)}
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"model", "window"}
    wkw = dict(_QUICK_WINDOW) if quick else {}
    mkw = dict(_QUICK_MODEL) if quick else {}
    tkw = dict(_QUICK_TRAIN) if quick else {}
    for k, v in overrides.items():
        if v is None and k in ("epochs",):
            continue
        if k in train_fields:
            tkw[k] = v
        elif k in model_fields:
            mkw[k] = v
        elif k in window_fields:
            wkw[k] = v
        else:
            raise ValueError(f"unknown training option {k!r}")
    if "n_obs" in mkw:
        wkw.setdefault("n_obs", mkw["n_obs"])
    window = WindowConfig(**wkw)
    mkw.setdefault("n_obs", window.n_obs)
    mkw.setdefault("vision_hw", window.input_shape("v")[1:])
    mkw.setdefault("tactile_hw", window.input_shape("t")[1:])
    mkw.setdefault("audio_hw", window.input_shape("a")[1:])
    if "task" in tkw and tkw["task"] is not None:
        mkw.setdefault("task", tkw["task"])
    model = ModelConfig(method=method, modalities=modalities, **mkw)
    return TrainConfig(model=model, window=window, quick=quick, **tkw)


def resolve_device(device: str) -> torch.device:
    """"auto" -> cuda if available else cpu; "cuda" without a GPU raises ValueError."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in DEVICES and not str(device).startswith("cuda:"):
        raise ValueError(f"unknown device {device!r}; expected one of {DEVICES}")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return torch.device(device)


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        return os.cpu_count() or 1


def lr_at(step: int, total_steps: int, config: TrainConfig) -> float:
    """Learning rate for optimizer step ``step`` (0-based)."""
    if config.warmup_steps > 0 and step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(1, total_steps - config.warmup_steps)
    prog = min(1.0, (step - config.warmup_steps) / span)
    lo = config.lr * config.min_lr_ratio
    return lo + 0.5 * (config.lr - lo) * (1 + math.cos(math.pi * prog))


@torch.no_grad()
def evaluate(model: PolicyNet, dataset: WindowDataset, *, batch_size: int = 32,
             device: str | torch.device = "cpu", class_weights: torch.Tensor | None = None,
             aux_pose_weight: float = 1.0) -> dict[str, float]:
    """Mean loss and exact-action accuracy over all windows (eval mode, centre crops)."""
    was_training = model.training
    model.eval()
    total, loss_sum, correct = 0, 0.0, 0
    for b in dataset.iter_batches(batch_size, shuffle=False, augment=False):
        b = b.to(device)
        out = model(b.inputs)
        loss, c = policy_loss(out, b.labels, b.actions, class_weights=class_weights,
                              pose=b.pose, aux_pose_weight=aux_pose_weight)
        loss_sum += float(loss) * b.size
        correct += int(c)
        total += b.size
    model.train(was_training)
    return {"loss": loss_sum / total, "acc": correct / total}


@dataclass
class TrainResult:
    out_dir: Path
    best_epoch: int
    best_metric: float
    epochs_run: int
    stopped_early: bool
    history: list[dict]
    model: PolicyNet  # the final (last-epoch) model, eval mode

    @property
    def best_checkpoint(self) -> Path:
        return self.out_dir / "best.json"

    @property
    def last_checkpoint(self) -> Path:
        return self.out_dir / "last.json"


def _atomic_text(path: Path, text: str | bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    mode = "wb" if isinstance(text, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(text)
    os.replace(tmp, path)


def _write_metrics(out_dir: Path, history: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
    w.writeheader()
    for row in history:
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in METRIC_COLUMNS})
    _atomic_text(out_dir / "metrics.csv", buf.getvalue())
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(9, 3.5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    ep = [r["epoch"] for r in history]
    for key, ax in (("loss", ax1), ("acc", ax2)):
        ax.plot(ep, [r[f"train_{key}"] for r in history], "o-", label="train")
        val = [r[f"val_{key}"] for r in history]
        if any(v is not None for v in val):
            ax.plot(ep, [np.nan if v is None else v for v in val], "s-", label="validation")
        ax.set_xlabel("epoch")
        ax.set_ylabel("cross-entropy loss" if key == "loss" else "action accuracy")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    _atomic_text(out_dir / "metrics.png", png.getvalue())


def _prepare_dataset(config: TrainConfig, data) -> WindowDataset:
    if isinstance(data, WindowDataset):
        if data.window != config.window:
            diff = [f.name for f in dataclasses.fields(WindowConfig)
                    if getattr(data.window, f.name) != getattr(config.window, f.name)]
            raise ValueError(f"dataset window config differs from the training config in "
                             f"field(s) {diff}; build the dataset with config.window")
        if data.modalities != config.model.modalities:
            data = data.with_modalities(config.model.modalities)
        if config.task is not None and data.task != config.task:
            raise ValueError(f"dataset of the wrong task: {data.task!r}, expected {config.task!r}")
        return data
    if isinstance(data, Episode):
        data = [data]
    if not isinstance(data, Sequence) or isinstance(data, (str, bytes)):
        raise ValueError(f"data must be a list of Episode or a WindowDataset, got "
                         f"{type(data).__name__}")
    return WindowDataset(data, config.window, config.model.modalities, config.task,
                         seed=config.seed)


def train(config: TrainConfig, data: Sequence[Episode] | WindowDataset,
          out_dir: str | os.PathLike, *, resume: bool = False, overwrite: bool = False,
          on_epoch_end: Callable[[int, dict], Any] | None = None) -> TrainResult:
    """Train a policy; see the module docstring for the files written.

    ``resume=True`` continues from ``out_dir/last`` if it exists (the training config must
    match except for epochs/device/threads/progress/patience; the dataset hash must match).
    Without ``resume`` or ``overwrite`` an existing run in ``out_dir`` is refused.
    ``on_epoch_end(epoch, metrics_row)`` is called after each epoch's checkpoint is written.
    torch's thread count is set to ``config.num_threads`` (default: all cores) for the run
    and restored afterwards.
    """
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(config.num_threads or available_cores())
    try:
        return _train(config, data, Path(out_dir), resume, overwrite, on_epoch_end)
    finally:
        torch.set_num_threads(prev_threads)


def _train(config: TrainConfig, data, out: Path, resume: bool, overwrite: bool,
           on_epoch_end) -> TrainResult:
    from tqdm.auto import tqdm  # noqa: PLC0415

    device = resolve_device(config.device)
    ds = _prepare_dataset(config, data)
    if config.model.task != ds.task:
        if config.task is not None:  # pragma: no cover - caught by _prepare_dataset
            raise ValueError(f"dataset of the wrong task: {ds.task!r}")
        config = dataclasses.replace(config, model=dataclasses.replace(config.model, task=ds.task))
    mcfg = config.model
    train_ds, val_ds = split_by_episode(ds, config.val_fraction, config.seed)
    if mcfg.aux_pose_head and not train_ds.has_pose:
        raise ValueError("aux_pose_head needs proprio['ee_pose'] in every episode")
    if mcfg.aux_contact_head and not train_ds.has_contact:
        raise ValueError("aux_contact_head needs the load on the held object (proprio['load'], "
                         "the recorded privileged.force of packing demonstrations) in every episode")
    tcfg_dict = config.to_dict()
    last = out / "last"
    resuming = (out / "last.json").exists()
    if resuming:
        if not resume and not overwrite:
            raise ValueError(f"{out} already holds a training run (last.json); pass resume=True "
                             "to continue it or overwrite=True to start again")
        resuming = resume
    if resuming:  # check compatibility before any expensive work
        meta = read_meta(last)
        if meta.get("dataset_hash") != ds.hash:
            raise ValueError(f"cannot resume: dataset hash {ds.hash} differs from the "
                             f"checkpoint's {meta.get('dataset_hash')}")
        stored = meta.get("train_config") or {}
        for k, v in tcfg_dict.items():
            # A field added after the checkpoint was written has its default there.
            have = stored[k] if k in stored else json_round_trip(_FIELD_DEFAULTS.get(k))
            if k in _NESTED_DEFAULTS and isinstance(have, dict):  # nested fields added later, likewise
                have = {**json_round_trip(_NESTED_DEFAULTS[k]), **have}
            if k not in _RESUME_MUTABLE and have != json_round_trip(v):
                raise ValueError(f"cannot resume: training config field {k!r} is "
                                 f"{json_round_trip(v)!r} but the checkpoint has {have!r}")
    stats = train_ds.normalization_stats()
    torch.manual_seed(config.seed)
    model = build_model(mcfg)
    model.set_normalization(stats)
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    cw = None
    if config.class_weighting:
        cw = class_weights_from_counts(train_ds.class_counts(), mcfg.head, mcfg.action_dims)
        cw = cw.to(device)
    kf = None
    if config.keyframe_weight != 1.0:
        kf = train_ds.keyframe_weights(config.keyframe_weight, config.keyframe_hold, config.keyframe_span)
    sampler_len = -(-len(train_ds) // config.batch_size)
    total_steps = config.epochs * sampler_len
    state: dict[str, Any] = dict(epoch=0, step=0, best_metric=-1.0, best_epoch=0,
                                 bad_epochs=0, stopped_early=False, history=[])
    common = dict(window_config=config.window, dataset_hash=ds.hash, frontends=ds.frontends,
                  train_config=tcfg_dict,
                  extra={"split": {"train": [e.episode_id for e in train_ds.episodes],
                                   "val": [] if val_ds is None else
                                   [e.episode_id for e in val_ds.episodes]},
                         "camera_source_wh": None if ds.camera_source_wh is None else list(ds.camera_source_wh),
                         "plant_time_step": ds.plant_time_step})
    if resuming:
        ck = load_checkpoint(last, expected_config=mcfg, expected_window=config.window)
        model.load_state_dict(ck.model.state_dict())
        model.to(device)
        if ck.meta.get("optimizer") is not None:
            ck.restore_optimizer(opt)  # an interrupted run: continue exactly
        # else a finished run being extended: the AdamW moments start afresh
        state = dict(ck.train_state)
    out.mkdir(parents=True, exist_ok=True)
    patience = config.early_stopping_patience
    for epoch in range(state["epoch"] + 1, config.epochs + 1):
        if state["stopped_early"]:
            break
        torch.manual_seed(int(np.random.SeedSequence([config.seed, epoch]).generate_state(1)[0]))
        model.train()
        t0 = time.perf_counter()
        n, loss_sum, correct = 0, 0.0, 0
        bar = tqdm(total=sampler_len, desc=f"epoch {epoch}/{config.epochs}",
                   disable=not config.progress, leave=False)
        for b in train_ds.iter_batches(config.batch_size, shuffle=True, seed=config.seed,
                                       epoch=epoch, augment=True,
                                       frame_sharing=config.frame_sharing,
                                       chunk_len=config.chunk_len):
            b = b.to(device)
            lr = lr_at(state["step"], total_steps, config)
            for g in opt.param_groups:
                g["lr"] = lr
            out_b = model(b.inputs if config.frame_sharing else b.dense())
            sw = None
            if kf is not None:
                sw = torch.from_numpy(np.array([kf[e][k] for e, k in zip(b.episode_index.tolist(),
                                                                          b.tick_index.tolist())]))
                sw = sw.to(device)
            loss, c = policy_loss(out_b, b.labels, b.actions, class_weights=cw, pose=b.pose,
                                  aux_pose_weight=config.aux_pose_weight, sample_weights=sw,
                                  contact=b.contact, aux_contact_weight=config.aux_contact_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip_norm:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
            opt.step()
            state["step"] += 1
            n += b.size
            loss_sum += loss.item() * b.size
            correct += int(c)
            bar.update(1)
            bar.set_postfix(loss=f"{loss_sum / n:.4f}", acc=f"{correct / n:.3f}")
        bar.close()
        dt = time.perf_counter() - t0
        row = dict(epoch=epoch, step=state["step"], lr=lr, train_loss=loss_sum / n,
                   train_acc=correct / n, val_loss=None, val_acc=None, epoch_time_s=dt,
                   train_samples_per_s=n / dt)
        if val_ds is not None:
            ev = evaluate(model, val_ds, batch_size=config.batch_size, device=device,
                          class_weights=cw, aux_pose_weight=config.aux_pose_weight)
            row["val_loss"], row["val_acc"] = ev["loss"], ev["acc"]
        metric = row["val_acc"] if val_ds is not None else row["train_acc"]
        state["history"] = list(state["history"]) + [row]
        state["epoch"] = epoch
        improved = metric > state["best_metric"]
        if improved:
            state["best_metric"], state["best_epoch"], state["bad_epochs"] = metric, epoch, 0
        else:
            state["bad_epochs"] += 1
        if patience is not None and state["bad_epochs"] >= patience:
            state["stopped_early"] = True
        if improved:
            save_checkpoint(out / "best", model, train_state=state, **common)
        finished = state["stopped_early"] or epoch == config.epochs
        save_checkpoint(last, model, train_state=state, optimizer=None if finished else opt,
                        **common)
        _write_metrics(out, state["history"])
        if config.progress:
            msg = (f"epoch {epoch}: loss {row['train_loss']:.4f} acc {row['train_acc']:.3f}")
            if val_ds is not None:
                msg += f" | val loss {row['val_loss']:.4f} acc {row['val_acc']:.3f}"
            tqdm.write(msg + (" *" if improved else ""))
        if on_epoch_end is not None:
            on_epoch_end(epoch, row)
    model.eval()
    return TrainResult(out, state["best_epoch"], state["best_metric"], state["epoch"],
                       state["stopped_early"], state["history"], model)


def json_round_trip(v: Any) -> Any:
    """How a value reads back from JSON (tuples -> lists)."""
    import json  # noqa: PLC0415

    return json.loads(json.dumps(v))


def train_from_args(method: str, modalities: str, episodes: Sequence[Episode] | WindowDataset,
                    out: str | os.PathLike, *, quick: bool = False, device: str = "auto",
                    resume: bool = False, seed: int = 0, epochs: int | None = None,
                    overwrite: bool = False, **overrides: Any) -> TrainResult:
    """CLI entry point: validate the method / modality letters, build the config, train.

    ``overrides`` are any TrainConfig / ModelConfig / WindowConfig fields (see
    :func:`make_train_config`), e.g. ``token_mode="per_modality"``, ``class_weighting=True``.
    """
    cfg = make_train_config(method, modalities, quick=quick, device=device, seed=seed,
                            epochs=epochs, **overrides)
    return train(cfg, episodes, out, resume=resume, overwrite=overwrite)
