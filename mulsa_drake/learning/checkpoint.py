"""Checkpoints: safetensors weights + JSON sidecar, written atomically, never pickled.

A checkpoint ``<dir>/<name>`` is two files:

* ``<name>.safetensors``: model tensors under ``model.<key>`` and, for resumable training
  checkpoints, AdamW state tensors under ``optim.<param index>.<key>``;
* ``<name>.json``: format version, ``model_config``, ``window_config``, ``normalization``
  (per-modality mean/std), ``task``, ``action_dims``, ``num_classes``, ``class_index``
  formula, ``input_shapes``, ``frontends`` (tactile / audio preprocessing used),
  ``dataset_hash``, ``train_config``, ``train_state`` (epoch, step, history...),
  ``optimizer`` (param groups), and the sha256 of the weights file.

Both are written to a temporary file in the same directory and moved into place with
``os.replace``; the weights go first and the JSON records their hash, so a torn pair (a
crash between the two replaces) is detected on load. Loading compares the stored config
against an expected one and the stored tensors against the model built from the config,
raising ValueError naming the first mismatching field or tensor.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import load_file, save_file

from mulsa_drake.learning.dataset import WindowConfig
from mulsa_drake.learning.models import ModelConfig, PolicyNet, build_model

FORMAT = "mulsa_drake.learning.checkpoint"
VERSION = 1
CLASS_INDEX_FORMULA = "sum_i (a_i + 1) * 3**(d - 1 - i), a_i in {-1,0,1}, axis 0 most significant"


def _stem(path: str | os.PathLike) -> Path:
    p = Path(path)
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p


def _atomic_write_bytes(target: Path, writer) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        writer(tmp)
        os.replace(tmp, target)  # atomic on POSIX; no fsync (a killed process loses nothing)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: Mapping[str, torch.Tensor],
                       meta: Mapping) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, v in tensors.items():
        _, pid, k = name.split(".", 2)
        state.setdefault(int(pid), {})[k] = v
    for name, v in meta.get("scalars", {}).items():
        pid, k = name.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(path: str | os.PathLike, model: PolicyNet, *,
                    window_config: WindowConfig | None = None,
                    dataset_hash: str | None = None, frontends: Mapping[str, str] | None = None,
                    train_config: Mapping | None = None, train_state: Mapping | None = None,
                    optimizer: torch.optim.Optimizer | None = None,
                    extra: Mapping | None = None) -> Path:
    """Write ``<path>.safetensors`` and ``<path>.json`` atomically; returns the JSON path."""
    stem = _stem(path)
    cfg: ModelConfig = model.config
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    opt_meta = None
    if optimizer is not None:
        ot, opt_meta = _optimizer_tensors(optimizer)
        tensors.update(ot)
    weights = stem.with_suffix(".safetensors")
    _atomic_write_bytes(weights, lambda tmp: save_file(tensors, tmp, metadata={"format": FORMAT}))
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "weights_file": weights.name,
        "weights_sha256": _sha256(weights),
        "model_config": cfg.to_dict(),
        "window_config": None if window_config is None else window_config.to_dict(),
        "normalization": model.normalization(),
        "task": cfg.task,
        "action_dims": cfg.action_dims,
        "num_classes": cfg.num_classes,
        "head": cfg.head,
        "class_index": CLASS_INDEX_FORMULA,
        "input_shapes": {m: list(s) for m, s in cfg.input_shapes().items()},
        "frontends": dict(frontends or {}),
        "dataset_hash": dataset_hash,
        "train_config": None if train_config is None else dict(train_config),
        "train_state": None if train_state is None else dict(train_state),
        "optimizer": opt_meta,
        "torch_version": torch.__version__,
        **(dict(extra) if extra else {}),
    }
    text = json.dumps(meta, indent=1, sort_keys=False)
    js = stem.with_suffix(".json")

    def write_json(tmp: str) -> None:
        with open(tmp, "w") as f:
            f.write(text)

    _atomic_write_bytes(js, write_json)
    return js


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode) and everything in the sidecar."""

    model: PolicyNet
    model_config: ModelConfig
    window_config: WindowConfig | None
    meta: dict
    optimizer_tensors: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def normalization(self) -> dict:
        return self.meta["normalization"]

    @property
    def train_state(self) -> dict | None:
        return self.meta.get("train_state")

    def restore_optimizer(self, optimizer: torch.optim.Optimizer) -> None:
        if self.meta.get("optimizer") is None:
            raise ValueError("checkpoint has no optimizer state")
        _restore_optimizer(optimizer, self.optimizer_tensors, self.meta["optimizer"])


def read_meta(path: str | os.PathLike) -> dict:
    """The JSON sidecar of a checkpoint (validated format), without loading tensors."""
    js = _stem(path).with_suffix(".json")
    if not js.is_file():
        raise ValueError(f"no checkpoint at {str(_stem(path))!r} ({js.name} missing)")
    with open(js) as f:
        meta = json.load(f)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{js} is not a {FORMAT} file")
    if meta.get("version") != VERSION:
        raise ValueError(f"{js}: checkpoint version {meta.get('version')} != supported {VERSION}")
    return meta


def _compare(kind: str, stored: Mapping, expected: Mapping) -> None:
    for k in expected:
        sv, ev = stored.get(k, "<missing>"), expected[k]
        if isinstance(sv, list):
            sv = tuple(sv)
        if isinstance(ev, list):
            ev = tuple(ev)
        if sv != ev:
            raise ValueError(f"checkpoint {kind} field {k!r} is {sv!r} but expected {ev!r}")


def load_checkpoint(path: str | os.PathLike, *, expected_config: ModelConfig | None = None,
                    expected_input_shapes: Mapping[str, tuple[int, ...]] | None = None,
                    expected_window: WindowConfig | None = None,
                    map_location: str | torch.device = "cpu") -> Checkpoint:
    """Load a checkpoint, refusing mismatches with a ValueError naming the field.

    ``expected_config``: every ModelConfig field must match. ``expected_input_shapes``:
    {modality: (N, C, H, W)} must match the stored input shapes. ``expected_window``:
    every WindowConfig field must match. The model is returned in eval mode.
    """
    stem = _stem(path)
    meta = read_meta(stem)
    weights = stem.with_suffix(".safetensors")
    if not weights.is_file():
        raise ValueError(f"checkpoint weights file {weights} is missing")
    if _sha256(weights) != meta["weights_sha256"]:
        raise ValueError(f"{weights} does not match the sha256 recorded in {stem}.json "
                         "(torn or modified checkpoint)")
    cfg = ModelConfig.from_dict(meta["model_config"])
    if expected_config is not None:
        _compare("model_config", cfg.to_dict(), expected_config.to_dict())
    stored_shapes = {m: tuple(s) for m, s in meta["input_shapes"].items()}
    if stored_shapes != cfg.input_shapes():
        raise ValueError(f"checkpoint input_shapes {stored_shapes} disagree with its "
                         f"model_config {cfg.input_shapes()}")
    if expected_input_shapes is not None:
        exp = {m: tuple(s) for m, s in expected_input_shapes.items()}
        for m in sorted(set(exp) | set(stored_shapes)):
            if stored_shapes.get(m) != exp.get(m):
                raise ValueError(f"checkpoint input_shapes[{m!r}] is {stored_shapes.get(m)} "
                                 f"but expected {exp.get(m)}")
    window = None
    if meta.get("window_config") is not None:
        window = WindowConfig.from_dict(meta["window_config"])
    if expected_window is not None:
        if window is None:
            raise ValueError("checkpoint has no window_config but one was expected")
        _compare("window_config", window.to_dict(), expected_window.to_dict())
    tensors = load_file(str(weights), device="cpu")
    model = build_model(cfg, load_pretrained=False)
    own = model.state_dict()
    sd = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    for k in own:
        if k not in sd:
            raise ValueError(f"checkpoint lacks tensor {k!r} required by its model_config")
        if tuple(sd[k].shape) != tuple(own[k].shape):
            raise ValueError(f"checkpoint tensor {k!r} has shape {tuple(sd[k].shape)} but the "
                             f"model needs {tuple(own[k].shape)}")
    extra = sorted(set(sd) - set(own))
    if extra:
        raise ValueError(f"checkpoint has unexpected tensor(s) {extra[:5]}")
    model.load_state_dict(sd, strict=True)
    model.to(map_location).eval()
    opt = {k: v for k, v in tensors.items() if k.startswith("optim.")}
    return Checkpoint(model, cfg, window, meta, opt)


def load_policy(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> PolicyNet:
    """Just the model (eval mode) of a checkpoint."""
    return load_checkpoint(path, map_location=map_location).model
