"""Policies: MulSA (multisensory self-attention), Direct Concat, Du et al. 2022 (LSTM).

All three share the encoders: one torchvision ResNet-18 (``weights=None``) per modality,
first conv changed to the modality's channels (vision 3, tactile 6, audio 1; +2 with
``coord_conv``), ``fc`` replaced by a linear projection to D. Each observation (frame or
0.5 s log-mel) is encoded separately, giving N features of size D per modality.

* ``mulsa`` (paper): the M*N features are tokens (modality-major order: all v, then a,
  then t, each oldest -> newest) plus a learned modality embedding and a learned time
  embedding; one standard multi-head self-attention layer (8 heads) over all tokens
  (cross-modality, cross-time and both), residual + LayerNorm; the M*N outputs are
  concatenated and an MLP (1024, 1024) maps them to action logits. With
  ``token_mode="per_modality"`` (authors' code) each modality gives one token, its N
  features concatenated (token size N*D), with a modality embedding and no time embedding.
* ``direct_concat``: the M*N features concatenated, same MLP, no attention.
* ``du_lstm``: Du et al. 2022 ("Play it by ear") fuse vision and audio per time step and
  run an LSTM over time. Adapted to 3 modalities: at each of the N steps the M features
  are concatenated (M*D), a 1-layer LSTM (hidden ``lstm_hidden``) runs over the N steps
  oldest -> newest, and its last hidden state goes to the same MLP head.

A model built for a modality subset has encoders only for those modalities and never
reads the others from its input dict.

Inputs (a dict keyed by modality letter) are either dense ``(B, N, C, H, W)`` float
tensors (images in [0, 1], audio raw log-mel) or :class:`SharedFrames` (distinct frames
plus a (B, N) index; each distinct frame is encoded once). Both give the same outputs, in
training mode too: BatchNorm layers weight each distinct frame by how many times the
windows use it, so batch statistics equal those of the naive per-window batch.
Normalisation (per-channel mean/std from the training split) is part of the model
(buffers), so callers feed unnormalised inputs.

Heads: ``head="joint"`` (default, authors' code) gives 3^d logits, class index
sum_i (a_i + 1) 3^(d-1-i); ``head="per_dim"`` gives (B, d, 3) logits, class a_i + 1 per axis.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import resnet18

from mulsa_drake.learning.dataset import (
    MODALITY_CHANNELS,
    MODALITY_NAMES,
    SharedFrames,
    WindowConfig,
    config_from_dict,
    parse_modalities,
)
from mulsa_drake.learning.episode import ACTION_DIMS, CONTACT_CONDITIONS, TASKS, class_to_action

METHODS = ("mulsa", "direct_concat", "du_lstm")
TOKEN_MODES = ("per_frame", "per_modality")
HEADS = ("joint", "per_dim")
ENCODERS = ("resnet18", "small_cnn")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a policy (paper values by default).

    Attributes:
        method: "mulsa", "direct_concat" or "du_lstm".
        modalities: non-empty subset of "vat" (stored in canonical order).
        task: "packing" (d = 3) or "pouring" (d = 2).
        n_obs: observations per modality (N).
        feature_dim: encoder output size D (paper 256).
        num_heads: attention heads (mulsa).
        mlp_hidden: hidden sizes of the action MLP.
        dropout: dropout in the MLP (and attention weights).
        modality_dropout: in training only, the probability that a sample's features of one
            modality (all its N observations) are zeroed before the fusion, drawn per sample
            and modality; a sample keeps at least one modality. It stops a fused policy from
            fitting its decisions to the modality that identifies an episode most easily
            (session 16: the camera) while another carries the cue. 0: off.
        history_dropout: in training only, the probability that a sample's older observations
            (all but the newest of every modality) are zeroed before the fusion, drawn per
            sample. Such a sample must be decided from the present alone, not from the motion
            the history shows (the copycat policy of Wen et al., NeurIPS 2020, which keeps
            going the way it already goes). 0: off.
        token_mode: "per_frame" (paper, M*N tokens) or "per_modality" (authors' code, M tokens).
        attention_average_heads: return attention averaged over heads (B, T, T) instead of
            per head (B, heads, T, T).
        head: "joint" (3^d classes) or "per_dim" (d three-way heads).
        aux_pose_head: auxiliary end-effector pose regression from the fused feature (p_WT and
            the tool axis z_T in World, standardised by the training set's mean/std).
        aux_contact_head: in training only, a linear head on each modality's encoder predicts,
            from that modality's newest observation, what the held object is touching
            (``CONTACT_CONDITIONS[task]``: packing's base) at ticks in contact (recorded load
            over ``CONTACT_LOAD``); cross-entropy averaged over the modalities, weighted by
            ``TrainConfig.aux_contact_weight``. Each encoder must then carry whatever its
            modality tells of the contact, where the action loss alone asks it only at the
            few ticks that decide a response. Packing only. The heads do not feed the action.
        coord_conv: append two coordinate channels (x, y in [-1, 1]) to image inputs.
        lstm_hidden: LSTM hidden size (du_lstm).
        vision_hw, tactile_hw, audio_hw: (H, W) of one observation fed to the model.
        vision_weights: optional local ResNet-18 weights file (safetensors or torch state
            dict) for the vision trunk; fc weights are ignored.
        encoder: "resnet18" (paper) or "small_cnn" (four 3x3 conv-BN-ReLU layers, 16-32-64-64
            channels, stride 2, flattened: keeps where things are; for CPU-sized presets).
    """

    method: str = "mulsa"
    modalities: str = "vat"
    task: str = "packing"
    n_obs: int = 6
    feature_dim: int = 256
    num_heads: int = 8
    mlp_hidden: tuple[int, ...] = (1024, 1024)
    dropout: float = 0.0
    modality_dropout: float = 0.0
    history_dropout: float = 0.0
    token_mode: str = "per_frame"
    attention_average_heads: bool = False
    head: str = "joint"
    aux_pose_head: bool = False
    aux_contact_head: bool = False
    coord_conv: bool = False
    lstm_hidden: int = 256
    vision_hw: tuple[int, int] = (96, 128)
    tactile_hw: tuple[int, int] = (96, 128)
    audio_hw: tuple[int, int] = (64, 50)
    vision_weights: str | None = None
    encoder: str = "resnet18"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; expected one of {METHODS}")
        object.__setattr__(self, "modalities", parse_modalities(self.modalities))
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; expected one of {TASKS}")
        if self.token_mode not in TOKEN_MODES:
            raise ValueError(f"unknown token_mode {self.token_mode!r}; "
                             f"expected one of {TOKEN_MODES}")
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; expected one of {HEADS}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}; expected one of {ENCODERS}")
        if self.vision_weights and self.encoder != "resnet18":
            raise ValueError("vision_weights are ResNet-18 weights; they need encoder='resnet18'")
        for name in ("modality_dropout", "history_dropout"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float)) and 0.0 <= p < 1.0):
                raise ValueError(f"{name} must be in [0, 1), got {p!r}")
        for name in ("n_obs", "feature_dim", "num_heads", "lstm_hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        object.__setattr__(self, "mlp_hidden", tuple(int(h) for h in self.mlp_hidden))
        for name in ("vision_hw", "tactile_hw", "audio_hw"):
            v = tuple(int(x) for x in getattr(self, name))
            if len(v) != 2 or min(v) < 1:
                raise ValueError(f"{name} must be (H, W) of positive ints, got {v}")
            object.__setattr__(self, name, v)
        if self.method == "mulsa" and self.token_dim % self.num_heads:
            raise ValueError(f"token size {self.token_dim} is not divisible by num_heads "
                             f"{self.num_heads}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.aux_contact_head and not CONTACT_CONDITIONS[self.task]:
            raise ValueError(f"aux_contact_head: task {self.task!r} has no contact conditions "
                             f"(tasks with some: {[t for t, c in CONTACT_CONDITIONS.items() if c]})")

    @property
    def action_dims(self) -> int:
        return ACTION_DIMS[self.task]

    @property
    def num_classes(self) -> int:
        return 3**self.action_dims

    @property
    def token_dim(self) -> int:
        return self.feature_dim * (self.n_obs if self.token_mode == "per_modality" else 1)

    @property
    def num_tokens(self) -> int:
        m = len(self.modalities)
        return m if self.token_mode == "per_modality" else m * self.n_obs

    def input_shape(self, modality: str) -> tuple[int, int, int, int]:
        """(N, C, H, W) expected for ``modality``."""
        hw = {"v": self.vision_hw, "t": self.tactile_hw, "a": self.audio_hw}[modality]
        return (self.n_obs, MODALITY_CHANNELS[modality], *hw)

    def input_shapes(self) -> dict[str, tuple[int, int, int, int]]:
        return {m: self.input_shape(m) for m in self.modalities}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "ModelConfig":
        return config_from_dict(cls, d)

    @classmethod
    def for_window(cls, window: WindowConfig, **kwargs) -> "ModelConfig":
        """Config whose input sizes match ``window``'s crops and mel size."""
        return cls(n_obs=window.n_obs, vision_hw=window.input_shape("v")[1:],
                   tactile_hw=window.input_shape("t")[1:], audio_hw=window.input_shape("a")[1:],
                   **kwargs)


# ---------------------------------------------------------------- building blocks

def per_sample_mean_var(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(U, C, H, W) -> the spatial mean and biased variance per sample and channel, (U, C) each,
    in two passes (mean, then the centred square): to fp32 rounding what ``torch.var_mean``
    gives, 5-7x faster on one CPU thread (var_mean was a fifth of a training step;
    ``benchmarks/bench_training.py``)."""
    mean_u = x.mean(dim=(2, 3))
    xc = x - mean_u[:, :, None, None]
    return mean_u, (xc * xc).mean(dim=(2, 3))


def per_sample_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sum over H, W of a * b, (U, C); ``einsum("uchw,uchw->uc")`` takes 2-8x longer on CPU."""
    return (a * b).sum(dim=(2, 3))


class _WeightedBatchNormFn(torch.autograd.Function):
    """Training-mode batch norm with per-sample weights w (sample u counts w_u times).

    Forward: mu = sum_u w_u m_u / sum w, var = sum_u w_u (v_u + (m_u - mu)^2) / sum w from
    the per-sample spatial mean m_u and variance v_u; y = gamma (x - mu) / sqrt(var + eps)
    + beta. Backward (g = dL/dy of the distinct samples, already summed over copies;
    n = sum(w) H W; xh = normalised x): dx_u = gamma / sigma * (g_u - w_u / n *
    (sum g + xh_u * sum g xh)), dgamma = sum g xh, dbeta = sum g.
    """

    @staticmethod
    def forward(ctx, x, w, gamma, beta, eps):
        wn = (w / w.sum()).to(x.dtype)
        mean_u, var_u = per_sample_mean_var(x)
        mean = (wn[:, None] * mean_u).sum(0)
        var = (wn[:, None] * (var_u + (mean_u - mean).square())).sum(0)
        invstd = torch.rsqrt(var + eps)
        scale = gamma * invstd
        shift = beta - mean * scale
        y = torch.addcmul(shift.view(1, -1, 1, 1), x, scale.view(1, -1, 1, 1))
        ctx.save_for_backward(x, w, mean, invstd, gamma)
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gy, _gmean, _gvar):
        x, w, mean, invstd, gamma = ctx.saved_tensors
        u, c, h, wd = x.shape
        n = w.sum().to(x.dtype) * (h * wd)
        sg_u = gy.sum(dim=(2, 3))  # (U, C)
        sgx_u = per_sample_dot(gy, x)  # (U, C)
        sum_g = sg_u.sum(0)
        sum_gxh = invstd * (sgx_u.sum(0) - mean * sum_g)
        k = gamma * invstd  # (C,)
        wn = (w.to(x.dtype) / n)[:, None]  # (U, 1)
        a = k * wn * sum_gxh * invstd  # coefficient of (x - mean), (U, C)
        b = a * mean - k * wn * sum_g
        dx = torch.addcmul(b.view(u, c, 1, 1), x, -a.view(u, c, 1, 1))
        dx.addcmul_(gy, k.view(1, c, 1, 1))
        return dx, None, sum_gxh, sum_g, None


class WeightedBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d that, when ``sample_weight`` is set in training, weights each sample.

    With sample i repeated w_i times in the naive batch, weighted statistics on the
    distinct samples equal the naive batch statistics exactly (mean, biased variance for
    normalising, unbiased variance for the running estimate), and so do the gradients, so
    frame-shared encoding matches per-window encoding in training as well as in evaluation.
    Without weights (or in eval mode) it is the standard BatchNorm2d.
    """

    sample_weight: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.sample_weight
        if w is None or not self.training or not self.track_running_stats or not self.affine:
            return super().forward(x)
        y, mean, var = _WeightedBatchNormFn.apply(x, w, self.weight, self.bias, self.eps)
        with torch.no_grad():
            n = float(w.sum()) * x.shape[2] * x.shape[3]
            mom = 0.1 if self.momentum is None else self.momentum
            self.running_mean.mul_(1 - mom).add_(mean, alpha=mom)
            self.running_var.mul_(1 - mom).add_(var * (n / max(n - 1, 1)), alpha=mom)
            self.num_batches_tracked.add_(1)
        return y


def _coord_channels(x: torch.Tensor) -> torch.Tensor:
    u, _, h, w = x.shape
    kw = dict(device=x.device, dtype=x.dtype)
    ys = torch.linspace(-1, 1, h, **kw).view(1, 1, h, 1).expand(u, 1, h, w)
    xs = torch.linspace(-1, 1, w, **kw).view(1, 1, 1, w).expand(u, 1, h, w)
    return torch.cat([x, xs, ys], 1)


def _small_cnn(in_channels: int, feature_dim: int, hw: tuple[int, int]) -> nn.Sequential:
    """Four 3x3 conv-BN-ReLU layers (16, 32, 64, 64 channels, stride 2), flattened, Linear."""
    layers: list[nn.Module] = []
    c, (h, w) = in_channels, hw
    for c_out in (16, 32, 64, 64):
        conv = nn.Conv2d(c, c_out, kernel_size=3, stride=2, padding=1, bias=False)
        nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        layers += [conv, WeightedBatchNorm2d(c_out), nn.ReLU(inplace=True)]
        c, h, w = c_out, (h + 1) // 2, (w + 1) // 2
    layers += [nn.Flatten(), nn.Linear(c * h * w, feature_dim)]
    return nn.Sequential(*layers)


class FrameEncoder(nn.Module):
    """Trunk for one modality: (U, C, H, W) -> (U, D). Normalises its input.

    ``encoder="resnet18"``: torchvision ResNet-18 (first conv to C channels, fc -> D);
    ``"small_cnn"``: see :class:`ModelConfig` (needs the input ``hw``).
    """

    def __init__(self, in_channels: int, feature_dim: int, coord_conv: bool = False,
                 encoder: str = "resnet18", hw: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.coord_conv = coord_conv
        c_in = in_channels + (2 if coord_conv else 0)
        if encoder == "small_cnn":
            if hw is None:
                raise ValueError("encoder 'small_cnn' needs the input (H, W)")
            trunk = _small_cnn(c_in, feature_dim, hw)
        else:
            trunk = resnet18(weights=None, norm_layer=WeightedBatchNorm2d)
            trunk.conv1 = nn.Conv2d(c_in, 64, kernel_size=7, stride=2, padding=3, bias=False)
            nn.init.kaiming_normal_(trunk.conv1.weight, mode="fan_out", nonlinearity="relu")
            trunk.fc = nn.Linear(512, feature_dim)
        self.trunk = trunk
        self.register_buffer("norm_mean", torch.zeros(in_channels))
        self.register_buffer("norm_std", torch.ones(in_channels))
        self._bns = [m for m in trunk.modules() if isinstance(m, WeightedBatchNorm2d)]
        self.channels_last = False  # runtime choice, see PolicyNet.set_channels_last

    def forward(self, x: torch.Tensor, sample_weight: torch.Tensor | None = None) -> torch.Tensor:
        x = (x - self.norm_mean.view(1, -1, 1, 1)) / self.norm_std.view(1, -1, 1, 1)
        if self.coord_conv:
            x = _coord_channels(x)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        for bn in self._bns:
            bn.sample_weight = sample_weight
        try:
            return self.trunk(x)
        finally:
            for bn in self._bns:
                bn.sample_weight = None

    def load_trunk_weights(self, path: str | Path) -> list[str]:
        """Load a ResNet-18 state dict (torchvision key names) into the trunk, skipping fc.

        Accepts ``.safetensors`` or a torch file (read with ``weights_only=True``). If the
        first conv has extra input channels (coord_conv) the file's weights fill the first
        channels and the rest are zero. Returns the keys that were not loaded.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"vision weights file {str(path)!r} does not exist")
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file  # noqa: PLC0415

            sd = load_file(str(path))
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
            if isinstance(sd, dict) and "state_dict" in sd:
                sd = sd["state_dict"]
        own = self.trunk.state_dict()
        new, skipped = {}, []
        for k, v in sd.items():
            k = k.removeprefix("module.")
            if k.startswith("fc.") or k not in own:
                skipped.append(k)
                continue
            if k == "conv1.weight" and v.shape != own[k].shape:
                if v.shape[0] != own[k].shape[0] or v.shape[2:] != own[k].shape[2:]:
                    raise ValueError(f"conv1.weight in {path} has shape {tuple(v.shape)}, "
                                     f"trunk needs {tuple(own[k].shape)}")
                w = torch.zeros_like(own[k])
                c = min(v.shape[1], w.shape[1])
                w[:, :c] = v[:, :c]
                v = w
            if v.shape != own[k].shape:
                raise ValueError(f"{k} in {path} has shape {tuple(v.shape)}, trunk needs "
                                 f"{tuple(own[k].shape)}")
            new[k] = v
        self.trunk.load_state_dict(new, strict=False)
        return skipped


def _mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU(inplace=True)]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


@dataclass
class PolicyOutput:
    """logits: (B, 3^d) joint or (B, d, 3) per_dim; attention: (B, heads, T, T) (or
    (B, T, T) if averaged; rows are queries, columns keys) for mulsa, else None;
    pose: (B, 6) with the auxiliary head (in the target's units: p_WT in m, z_T in World),
    else None; pose_std: (6,) the training set's pose std, which scales the pose loss;
    contact_logits: (B, M, len(CONTACT_CONDITIONS[task])) per modality with the auxiliary
    contact head, else None."""

    logits: torch.Tensor
    attention: torch.Tensor | None = None
    pose: torch.Tensor | None = None
    pose_std: torch.Tensor | None = None
    contact_logits: torch.Tensor | None = None

    def __iter__(self):  # allows ``logits, attention = model(x)[:2]``-style unpacking
        return iter((self.logits, self.attention))

    def class_index(self) -> torch.Tensor:
        """(B,) joint class index of the argmax action."""
        if self.logits.dim() == 2:
            return self.logits.argmax(-1)
        digits = self.logits.argmax(-1)  # (B, d) in {0, 1, 2}
        d = digits.shape[-1]
        w = 3 ** torch.arange(d - 1, -1, -1, device=digits.device)
        return (digits * w).sum(-1)

    def action(self) -> torch.Tensor:
        """(B, d) argmax action in {-1, 0, 1} (int8)."""
        if self.logits.dim() == 3:
            return (self.logits.argmax(-1) - 1).to(torch.int8)
        d = round(math.log(self.logits.shape[-1], 3))
        return torch.from_numpy(class_to_action(self.class_index().cpu().numpy(), d)).to(
            self.logits.device)


class PolicyNet(nn.Module):
    """Encoders + fusion (``config.method``) + action head. See module docstring."""

    def __init__(self, config: ModelConfig, *, load_pretrained: bool = True) -> None:
        super().__init__()
        self.config = config
        c = config
        D, N, M = c.feature_dim, c.n_obs, len(c.modalities)
        self.encoders = nn.ModuleDict({
            m: FrameEncoder(MODALITY_CHANNELS[m], D, c.coord_conv and m != "a", c.encoder,
                            c.input_shape(m)[2:])
            for m in c.modalities
        })
        if c.vision_weights and load_pretrained:
            if "v" not in c.modalities:
                raise ValueError("vision_weights given but the model has no vision modality")
            self.encoders["v"].load_trunk_weights(c.vision_weights)
        fused_dim = M * N * D
        if c.method == "mulsa":
            T, E = c.num_tokens, c.token_dim
            self.modality_embedding = nn.Parameter(torch.randn(M, E) * 0.02)
            if c.token_mode == "per_frame":
                self.time_embedding = nn.Parameter(torch.randn(N, E) * 0.02)
            self.attention = nn.MultiheadAttention(E, c.num_heads, dropout=c.dropout,
                                                   batch_first=True)
            self.norm = nn.LayerNorm(E)
            fused_dim = T * E
        elif c.method == "du_lstm":
            self.lstm = nn.LSTM(M * D, c.lstm_hidden, batch_first=True)
            fused_dim = c.lstm_hidden
        out_dim = c.num_classes if c.head == "joint" else 3 * c.action_dims
        self.head = _mlp(fused_dim, c.mlp_hidden, out_dim, c.dropout)
        self.pose_head = _mlp(fused_dim, (256,), 6, 0.0) if c.aux_pose_head else None
        if self.pose_head is not None:  # the head predicts the standardised pose
            self.register_buffer("pose_mean", torch.zeros(6))
            self.register_buffer("pose_std", torch.ones(6))
        self.contact_heads = None
        if c.aux_contact_head:
            k = len(CONTACT_CONDITIONS[c.task])
            self.contact_heads = nn.ModuleDict({m: nn.Linear(D, k) for m in c.modalities})

    # -------------------------------------------------------------- normalisation
    def set_normalization(self, stats: Mapping[str, Mapping[str, list[float]]]) -> None:
        """Per-channel input mean/std for each modality of the model, and (key ``"pose"``,
        with the auxiliary head) the pose target's mean/std."""
        if self.pose_head is not None and "pose" in stats:
            mean = torch.as_tensor(stats["pose"]["mean"], dtype=torch.float32)
            std = torch.as_tensor(stats["pose"]["std"], dtype=torch.float32)
            if mean.shape != (6,) or std.shape != (6,) or torch.any(std <= 0):
                raise ValueError(f"pose stats need 6 means and 6 positive stds, got {mean.tolist()}, "
                                 f"{std.tolist()}")
            self.pose_mean.copy_(mean)
            self.pose_std.copy_(std)
        for m, enc in self.encoders.items():
            if m not in stats:
                raise ValueError(f"normalisation stats lack modality {m!r}")
            mean = torch.as_tensor(stats[m]["mean"], dtype=torch.float32)
            std = torch.as_tensor(stats[m]["std"], dtype=torch.float32)
            if mean.shape != enc.norm_mean.shape or std.shape != enc.norm_std.shape:
                raise ValueError(f"normalisation stats for {m!r} have {mean.numel()} channels, "
                                 f"model expects {enc.norm_mean.numel()}")
            if torch.any(std <= 0):
                raise ValueError(f"normalisation std for {m!r} must be positive")
            enc.norm_mean.copy_(mean)
            enc.norm_std.copy_(std)

    def set_channels_last(self, enabled: bool = True) -> "PolicyNet":
        """Run the encoders in channels-last memory format (oneDNN path). On CPU this cuts
        batch-1 inference latency several-fold; outputs agree to float rounding."""
        fmt = torch.channels_last if enabled else torch.contiguous_format
        for enc in self.encoders.values():
            enc.trunk.to(memory_format=fmt)
            enc.channels_last = enabled
        return self

    def normalization(self) -> dict[str, dict[str, list[float]]]:
        return {m: {"mean": e.norm_mean.tolist(), "std": e.norm_std.tolist()}
                for m, e in self.encoders.items()}

    # -------------------------------------------------------------- forward
    def _check(self, m: str, shape: tuple[int, ...], what: str) -> None:
        exp = self.config.input_shape(m)
        if tuple(shape) != exp[1:]:
            raise ValueError(f"{MODALITY_NAMES[m]} ({m!r}) {what} have per-observation shape "
                             f"{tuple(shape)}, model expects (C, H, W) = {exp[1:]}")

    def encode(self, modality: str, frames: torch.Tensor,
               sample_weight: torch.Tensor | None = None) -> torch.Tensor:
        """Encode (U, C, H, W) observations of one modality -> (U, D)."""
        if modality not in self.encoders:
            raise ValueError(f"model has no {modality!r} encoder (modalities "
                             f"{self.config.modalities!r})")
        self._check(modality, frames.shape[1:], "frames")
        return self.encoders[modality](frames, sample_weight)

    def encode_inputs(self, inputs: Mapping[str, torch.Tensor | SharedFrames]
                      ) -> dict[str, torch.Tensor]:
        """Per-modality features (B, N, D) from dense or shared inputs."""
        feats = {}
        n = self.config.n_obs
        for m in self.config.modalities:
            if m not in inputs:
                raise ValueError(f"batch lacks modality {m!r} ({MODALITY_NAMES[m]}) required by a "
                                 f"model with modalities {self.config.modalities!r}")
            x = inputs[m]
            if isinstance(x, SharedFrames):
                if x.index.dim() != 2 or x.index.shape[1] != n:
                    raise ValueError(f"{m!r} index must be (B, {n}), got {tuple(x.index.shape)}")
                w = None
                if self.training:
                    w = torch.bincount(x.index.flatten(), minlength=x.frames.shape[0]).to(
                        x.frames.dtype)
                f = self.encode(m, x.frames, w)
                feats[m] = f[x.index]
            else:
                if x.dim() != 5 or x.shape[1] != n:
                    raise ValueError(f"{MODALITY_NAMES[m]} ({m!r}) input must be "
                                     f"(B, {n}, C, H, W), got {tuple(x.shape)}")
                b = x.shape[0]
                feats[m] = self.encode(m, x.flatten(0, 1)).view(b, n, -1)
        return feats

    def drop_modalities(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        """``xs`` (per modality, (B, N, D)) with each sample's modality zeroed with probability
        ``config.modality_dropout`` (training only; at least one modality kept per sample)."""
        p = self.config.modality_dropout
        if not (self.training and p > 0 and len(xs) > 1):
            return xs
        b, dev = xs[0].shape[0], xs[0].device
        keep = torch.rand(b, len(xs), device=dev) >= p
        none = ~keep.any(1)
        if none.any():  # all dropped: keep one modality, drawn uniformly
            pick = torch.randint(len(xs), (int(none.sum()),), device=dev)
            keep[none.nonzero()[:, 0], pick] = True
        return [x * keep[:, i].view(b, 1, 1).to(x.dtype) for i, x in enumerate(xs)]

    def drop_history(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        """``xs`` (per modality, (B, N, D)) with each sample's N - 1 older observations zeroed
        in every modality with probability ``config.history_dropout`` (training only)."""
        p = self.config.history_dropout
        if not (self.training and p > 0 and xs[0].shape[1] > 1):
            return xs
        b, n = xs[0].shape[:2]
        drop = torch.rand(b, device=xs[0].device) < p
        keep = torch.ones(b, n, 1, device=xs[0].device)
        keep[drop, :-1] = 0.0
        return [x * keep.to(x.dtype) for x in xs]

    def fuse(self, feats: Mapping[str, torch.Tensor]) -> PolicyOutput:
        """Fusion + heads from per-modality features (B, N, D)."""
        c = self.config
        contact = None
        if self.contact_heads is not None and self.training:
            contact = torch.stack([self.contact_heads[m](feats[m][:, -1]) for m in c.modalities], 1)
        xs = self.drop_history(self.drop_modalities([feats[m] for m in c.modalities]))
        b = xs[0].shape[0]
        attn = None
        if c.method == "mulsa":
            if c.token_mode == "per_frame":
                tok = torch.cat([x + self.modality_embedding[i] for i, x in enumerate(xs)], 1)
                tok = tok + self.time_embedding.repeat(len(xs), 1)
            else:
                tok = torch.stack([x.flatten(1) for x in xs], 1) + self.modality_embedding
            y, attn = self.attention(tok, tok, tok, need_weights=True,
                                     average_attn_weights=c.attention_average_heads)
            fused = self.norm(tok + y).flatten(1)
        elif c.method == "direct_concat":
            fused = torch.cat(xs, 1).flatten(1)
        else:
            seq = torch.cat(xs, -1)  # (B, N, M*D)
            _, (h, _) = self.lstm(seq)
            fused = h[-1]
        logits = self.head(fused)
        if c.head == "per_dim":
            logits = logits.view(b, c.action_dims, 3)
        if self.pose_head is None:
            return PolicyOutput(logits, attn, contact_logits=contact)
        pose = self.pose_head(fused) * self.pose_std + self.pose_mean
        return PolicyOutput(logits, attn, pose, self.pose_std, contact)

    def forward(self, inputs: Mapping[str, torch.Tensor | SharedFrames]) -> PolicyOutput:
        return self.fuse(self.encode_inputs(inputs))


def build_model(config: ModelConfig, *, load_pretrained: bool = True) -> PolicyNet:
    return PolicyNet(config, load_pretrained=load_pretrained)


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


# ---------------------------------------------------------------- loss and metrics

def class_weights_from_counts(counts, head: str = "joint", action_dims: int | None = None
                              ) -> torch.Tensor:
    """Inverse-frequency class weights (authors' code).

    joint: w_c = n / (C_present * n_c) for classes present, 0 for absent ones, so the mean
    weight over training samples is 1. per_dim: the same per axis from the joint counts,
    returned as (d, 3).
    """
    counts = torch.as_tensor(counts, dtype=torch.float64)
    if head == "joint":
        present = counts > 0
        w = torch.zeros_like(counts)
        w[present] = counts.sum() / (present.sum() * counts[present])
        return w.float()
    d = action_dims or round(math.log(len(counts), 3))
    idx = torch.arange(len(counts))
    rows = []
    for i in range(d):
        digit = (idx // 3 ** (d - 1 - i)) % 3
        cc = torch.zeros(3, dtype=torch.float64).index_add_(0, digit, counts)
        present = cc > 0
        w = torch.zeros(3, dtype=torch.float64)
        w[present] = cc.sum() / (present.sum() * cc[present])
        rows.append(w)
    return torch.stack(rows).float()


def policy_loss(out: PolicyOutput, labels: torch.Tensor, actions: torch.Tensor, *,
                class_weights: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                aux_pose_weight: float = 1.0, sample_weights: torch.Tensor | None = None,
                contact: torch.Tensor | None = None, aux_contact_weight: float = 1.0
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, number of windows whose full action was predicted correctly).

    Cross-entropy over the joint classes, or the mean over axes of per-axis cross-entropy
    (``per_dim``); plus ``aux_pose_weight`` * MSE of the pose head if present, in units of
    the training set's pose std (each of the 6 components weighs alike).
    ``sample_weights`` (B,) weight each window's cross-entropy (weighted mean; None: all 1).
    With contact logits (the auxiliary contact head, training mode), plus
    ``aux_contact_weight`` * their cross-entropy against ``contact`` (B,) over the windows
    with a target (>= 0), averaged over windows and modalities.
    """
    def ce(logits, target, weight):
        if sample_weights is None:
            return F.cross_entropy(logits, target, weight=weight)
        per = F.cross_entropy(logits, target, weight=weight, reduction="none")
        w = sample_weights if weight is None else sample_weights * weight[target]
        return (per * sample_weights).sum() / w.sum()

    if out.logits.dim() == 2:
        loss = ce(out.logits, labels, class_weights)
    else:
        d = out.logits.shape[1]
        tgt = actions + 1
        losses = [ce(out.logits[:, i], tgt[:, i], None if class_weights is None else class_weights[i])
                  for i in range(d)]
        loss = torch.stack(losses).mean()
    if out.pose is not None:
        if pose is None:
            raise ValueError("model has an auxiliary pose head but the batch has no pose "
                             "targets (episodes need proprio['ee_pose'])")
        scale = out.pose_std if out.pose_std is not None else 1.0
        loss = loss + aux_pose_weight * F.mse_loss(out.pose / scale, pose / scale)
    if out.contact_logits is not None:
        if contact is None:
            raise ValueError("model has an auxiliary contact head but the batch has no contact "
                             "targets (episodes need proprio['load'])")
        hit = contact >= 0
        if bool(hit.any()):
            lg = out.contact_logits[hit]  # (b, M, K)
            tgt = contact[hit].repeat_interleave(lg.shape[1])
            loss = loss + aux_contact_weight * F.cross_entropy(lg.flatten(0, 1), tgt)
    correct = (out.class_index() == labels).sum()
    return loss, correct


def aggregate_attention_per_modality(attn: torch.Tensor, modalities: str,
                                     n_obs: int) -> torch.Tensor:
    """Per-modality attention score (paper Fig. 5), (B, M) summing to 1 over modalities.

    ``attn`` is (B, heads, T, T) or (B, T, T) with rows = queries and columns = keys,
    tokens modality-major (T = M * n_obs; pass n_obs=1 for token_mode="per_modality").
    Heads are averaged; the score of modality m is the attention all queries pay to m's
    tokens (sum over m's keys), averaged over the T queries. Columns follow
    ``modalities`` in canonical order "vat".
    """
    mods = parse_modalities(modalities)
    if attn.dim() == 4:
        attn = attn.mean(1)
    if attn.dim() != 3 or attn.shape[-1] != len(mods) * n_obs or attn.shape[-2] != attn.shape[-1]:
        raise ValueError(f"attention of shape {tuple(attn.shape)} does not match "
                         f"{len(mods)} modalities x {n_obs} tokens")
    per_key = attn.mean(1)  # (B, T): average over queries
    return per_key.view(attn.shape[0], len(mods), n_obs).sum(-1)
