"""Policies (mulsa_drake.learning.models): shapes, parameter counts, attention, ablations."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mulsa_drake.learning.dataset import SharedFrames, WindowDataset
from mulsa_drake.learning.episode import CONTACT_CONDITIONS
from mulsa_drake.learning.models import (
    ModelConfig,
    PolicyOutput,
    aggregate_attention_per_modality,
    build_model,
    class_weights_from_counts,
    count_parameters,
    policy_loss,
)
from mulsa_drake.learning.testing import tiny_episodes, tiny_model_config, tiny_window

RESNET18_NO_FC = 11_689_512 - (512 * 1000 + 1000)  # torchvision resnet18 minus its fc
CHANNELS = {"v": 3, "a": 1, "t": 6}


def expected_params(cfg: ModelConfig) -> int:
    """Independent parameter count from the architecture description."""
    D, N, M = cfg.feature_dim, cfg.n_obs, len(cfg.modalities)
    total = 0
    for m in cfg.modalities:
        c = CHANNELS[m] + (2 if cfg.coord_conv and m != "a" else 0)
        if cfg.encoder == "small_cnn":  # 3x3 convs (no bias) + BN (2 per channel), then Linear
            h, w = cfg.input_shape(m)[2:]
            for c_out in (16, 32, 64, 64):
                total += 9 * c * c_out + 2 * c_out
                c, h, w = c_out, (h + 1) // 2, (w + 1) // 2
            total += c * h * w * D + D
            continue
        total += RESNET18_NO_FC - 64 * 3 * 49 + 64 * c * 49 + 512 * D + D
    if cfg.method == "mulsa":
        E = D * (N if cfg.token_mode == "per_modality" else 1)
        T = M if cfg.token_mode == "per_modality" else M * N
        total += M * E + (N * E if cfg.token_mode == "per_frame" else 0)
        total += 4 * E * E + 4 * E + 2 * E
        fused = T * E
    elif cfg.method == "direct_concat":
        fused = M * N * D
    else:
        H = cfg.lstm_hidden
        total += 4 * H * (M * D + H) + 8 * H
        fused = H
    out = 3**cfg.action_dims if cfg.head == "joint" else 3 * cfg.action_dims
    d = fused
    for h in cfg.mlp_hidden:
        total += d * h + h
        d = h
    total += d * out + out
    if cfg.aux_pose_head:
        total += fused * 256 + 256 + 256 * 6 + 6
    if cfg.aux_contact_head:  # one linear head per modality over the task's contact conditions
        k = len(CONTACT_CONDITIONS[cfg.task])
        total += M * (D * k + k)
    return total


def random_inputs(cfg: ModelConfig, b: int = 2, mods=None, grad=False):
    g = torch.Generator().manual_seed(0)
    return {m: torch.rand(b, *cfg.input_shape(m), generator=g).requires_grad_(grad)
            for m in (mods or cfg.modalities)}


@pytest.mark.parametrize("method", ["mulsa", "direct_concat", "du_lstm"])
@pytest.mark.parametrize("mods", ["v", "va", "vt", "at", "vat"])
def test_shapes_and_parameter_counts(method, mods):
    torch.manual_seed(0)
    cfg = tiny_model_config(method, mods)
    model = build_model(cfg).eval()
    assert count_parameters(model) == expected_params(cfg)
    with torch.no_grad():
        out = model(random_inputs(cfg, 3))
    assert out.logits.shape == (3, 27)
    assert out.action().shape == (3, 3)
    if method == "mulsa":
        T = 6 * len(mods)
        assert out.attention.shape == (3, cfg.num_heads, T, T)
    else:
        assert out.attention is None


def test_small_cnn_encoder_counts_and_shapes():
    cfg = tiny_model_config("mulsa", "vat", encoder="small_cnn", coord_conv=True)
    model = build_model(cfg).eval()
    assert count_parameters(model) == expected_params(cfg)
    with torch.no_grad():
        out = model(random_inputs(cfg, 3))
    assert out.logits.shape == (3, 27)
    with pytest.raises(ValueError, match="encoder"):
        tiny_model_config("mulsa", "vat", encoder="vgg")
    with pytest.raises(ValueError, match="resnet18"):
        tiny_model_config("mulsa", "vat", encoder="small_cnn", vision_weights="w.safetensors")


@pytest.mark.parametrize("kw", [
    dict(method="mulsa"), dict(method="direct_concat"), dict(method="du_lstm"),
    dict(method="mulsa", token_mode="per_modality", aux_pose_head=True, coord_conv=True),
])
def test_paper_size_parameter_counts(kw):
    cfg = ModelConfig(**kw)
    model = build_model(cfg)
    assert count_parameters(model) == expected_params(cfg)
    if kw == dict(method="mulsa"):
        assert cfg.feature_dim == 256 and cfg.num_heads == 8 and cfg.mlp_hidden == (1024, 1024)


def test_pose_loss_is_in_units_of_the_training_sets_std():
    """The auxiliary pose MSE weighs each component by the training set's spread: a 1 mm
    error where the TCP varies by 1 mm costs what a 0.01 error of the tool axis costs where
    it varies by 0.01; the head predicts in the target's units (mean + std * output)."""
    cfg = tiny_model_config("mulsa", "vat", aux_pose_head=True)
    model = build_model(cfg).eval()
    mean, std = [0.5, 0.0, 0.15, 0.0, 0.0, -1.0], [1e-3, 1e-3, 2e-2, 1e-2, 1e-2, 1e-3]
    model.set_normalization({"pose": {"mean": mean, "std": std}, **{
        m: {"mean": enc.norm_mean.tolist(), "std": enc.norm_std.tolist()} for m, enc in model.encoders.items()}})
    with torch.no_grad():
        out = model(random_inputs(cfg, 2))
    labels, actions = torch.tensor([13, 13]), torch.zeros(2, 3, dtype=torch.long)
    ce = F.cross_entropy(out.logits, labels)
    for k, step in ((0, 1e-3), (3, 1e-2)):  # one std off in one component
        target = out.pose.clone()
        target[:, k] += step
        loss, _ = policy_loss(out, labels, actions, pose=target, aux_pose_weight=6.0)
        assert float(loss - ce) == pytest.approx(1.0, rel=1e-3)
    with pytest.raises(ValueError, match="6 positive stds"):
        model.set_normalization({"pose": {"mean": mean, "std": [0.0] * 6}})


def test_pouring_per_dim_head_per_modality_tokens_and_pose():
    cfg = tiny_model_config("mulsa", "vat", task="pouring", head="per_dim",
                            token_mode="per_modality", aux_pose_head=True,
                            attention_average_heads=True)
    model = build_model(cfg).eval()
    assert count_parameters(model) == expected_params(cfg)
    out = model(random_inputs(cfg, 4))
    assert out.logits.shape == (4, 2, 3)
    assert out.attention.shape == (4, 3, 3)
    assert out.pose.shape == (4, 6)
    labels = torch.tensor([0, 4, 8, 3])
    actions = torch.tensor([[-1, -1], [0, 0], [1, 1], [0, -1]])
    loss, correct = policy_loss(out, labels, actions, pose=torch.zeros(4, 6))
    assert loss.ndim == 0 and 0 <= int(correct) <= 4
    with pytest.raises(ValueError, match="pose"):
        policy_loss(out, labels, actions)
    scores = aggregate_attention_per_modality(out.attention, "vat", 1)
    assert torch.allclose(scores.sum(-1), torch.ones(4), atol=1e-5)


def test_attention_weights_are_distributions_and_aggregate():
    cfg = tiny_model_config("mulsa", "vat")
    model = build_model(cfg).eval()
    with torch.no_grad():
        out = model(random_inputs(cfg, 2))
    a = out.attention
    assert torch.all(a >= 0)
    assert torch.allclose(a.sum(-1), torch.ones_like(a.sum(-1)), atol=1e-5)
    scores = aggregate_attention_per_modality(a, "vat", 6)
    assert scores.shape == (2, 3)
    assert torch.allclose(scores.sum(-1), torch.ones(2), atol=1e-5)
    # hand check: averaged over heads and queries, then summed over each modality's keys
    ref = a.mean(1).mean(1).view(2, 3, 6).sum(-1)
    assert torch.allclose(scores, ref)
    with pytest.raises(ValueError, match="does not match"):
        aggregate_attention_per_modality(a, "va", 6)


@pytest.mark.parametrize("method", ["mulsa", "direct_concat", "du_lstm"])
def test_ablated_modalities_are_never_read(method):
    cfg = tiny_model_config(method, "va")
    model = build_model(cfg).train()
    assert set(model.encoders) == {"v", "a"}
    full = tiny_model_config(method, "vat")
    x = random_inputs(full, 2, grad=True)
    out = model(x)
    out.logits.sum().backward()
    assert x["t"].grad is None or torch.all(x["t"].grad == 0)
    assert x["v"].grad is not None and x["v"].grad.abs().sum() > 0
    # absent modalities may be missing altogether
    model.eval()
    with torch.no_grad():
        y1 = model({m: x[m].detach() for m in "va"}).logits
        y2 = model({m: x[m].detach() for m in "vat"}).logits
    assert torch.equal(y1, y2)
    with pytest.raises(ValueError, match="lacks modality 'a'"):
        model({"v": x["v"].detach()})


def test_input_shape_is_checked():
    cfg = tiny_model_config("mulsa", "v")
    model = build_model(cfg).eval()
    with pytest.raises(ValueError, match="vision"):
        model({"v": torch.rand(1, 6, 3, 20, 20)})


@pytest.fixture(scope="module")
def small_dataset():
    return WindowDataset(tiny_episodes(n=2, duration_s=4.0), tiny_window(), "vat")


@pytest.mark.parametrize("method,encoder", [("mulsa", "resnet18"), ("du_lstm", "resnet18"),
                                            ("mulsa", "small_cnn")])
def test_frame_shared_equals_naive_encoding(small_dataset, method, encoder):
    torch.manual_seed(0)
    cfg = tiny_model_config(method, "vat", encoder=encoder)
    model_a = build_model(cfg)
    model_a.set_normalization(small_dataset.normalization_stats())
    init = {k: v.clone() for k, v in model_a.state_dict().items()}
    model_b = build_model(cfg)
    model_b.load_state_dict(init)
    idx = list(range(0, 30))  # consecutive ticks share frames
    b = small_dataset.collate(idx, np.random.default_rng(0))
    assert b.num_unique_frames()["v"] < len(idx) * 6
    # training mode: BatchNorm batch statistics must match too
    model_a.train()
    model_b.train()
    torch.testing.assert_close(model_a(b.inputs).logits, model_b(b.dense()).logits,
                               rtol=1e-4, atol=1e-5)
    if method != "mulsa":
        return
    # gradients and running statistics: compare in float64 (float32 differs only by rounding)
    model_a.load_state_dict(init)
    model_b.load_state_dict(init)
    model_a.double()
    model_b.double()
    b = small_dataset.collate(list(range(0, 30, 5)), np.random.default_rng(1))  # 6 windows
    shared = {m: SharedFrames(s.frames.double(), s.index) for m, s in b.inputs.items()}
    out_s = model_a(shared)
    out_d = model_b({m: s.dense() for m, s in shared.items()})
    torch.testing.assert_close(out_s.logits, out_d.logits, rtol=1e-9, atol=1e-10)
    out_s.logits.square().sum().backward()
    out_d.logits.square().sum().backward()
    for (n, pa), (_, pb) in zip(model_a.named_parameters(), model_b.named_parameters(),
                                strict=True):
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-7, atol=1e-9, msg=n)
    for (n, ba), (_, bb) in zip(model_a.named_buffers(), model_b.named_buffers(), strict=True):
        torch.testing.assert_close(ba, bb, rtol=1e-9, atol=1e-12, msg=n)
    model_a.eval()
    model_b.eval()
    with torch.no_grad():
        dense = {m: s.dense() for m, s in shared.items()}
        torch.testing.assert_close(model_a(shared).logits, model_b(dense).logits,
                                   rtol=1e-9, atol=1e-10)


def test_batchnorm_statistics_match_torch():
    """The weighted BatchNorm's two-pass per-sample statistics are torch.var_mean's (and its
    product sum einsum's) to rounding, also for activations far from zero mean."""
    from mulsa_drake.learning.models import per_sample_dot, per_sample_mean_var

    g = torch.Generator().manual_seed(3)
    x = torch.randn(7, 5, 6, 8, generator=g, dtype=torch.float64) * 0.01 + 40.0
    gy = torch.randn(7, 5, 6, 8, generator=g, dtype=torch.float64)
    var, mean = torch.var_mean(x, dim=(2, 3), unbiased=False)
    m, v = per_sample_mean_var(x)
    torch.testing.assert_close(m, mean, rtol=1e-14, atol=0)
    torch.testing.assert_close(v, var, rtol=1e-9, atol=0)
    assert float(v.min()) > 5e-5  # the 1e-4 variance, not lost to cancellation
    torch.testing.assert_close(per_sample_dot(gy, x), torch.einsum("uchw,uchw->uc", gy, x), rtol=1e-12, atol=1e-12)
    m32, v32 = per_sample_mean_var(x.float())
    torch.testing.assert_close(v32.double(), var, rtol=2e-3, atol=0)


def test_class_weights_inverse_frequency():
    counts = np.zeros(27, int)
    counts[[0, 13, 26]] = [10, 30, 60]
    w = class_weights_from_counts(counts)
    assert w[1] == 0 and torch.isclose((w[[0, 13, 26]] * torch.tensor([10., 30., 60.])).sum(),
                                       torch.tensor(100.0))
    assert torch.isclose(w[0] / w[26], torch.tensor(6.0))
    wd = class_weights_from_counts(counts, "per_dim", 3)
    assert wd.shape == (3, 3)


def test_mulsa_overfits_tiny_dataset():
    """> 95 % train accuracy (train-mode BatchNorm, no augmentation) within 30 steps."""
    torch.manual_seed(0)
    ds = WindowDataset(tiny_episodes(n=1, duration_s=3.0), tiny_window(), "vat")
    cfg = tiny_model_config("mulsa", "vat")
    model = build_model(cfg)
    model.set_normalization(ds.normalization_stats())
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    model.train()
    step, epoch = 0, 0
    while step < 30:
        for b in ds.iter_batches(16, shuffle=True, seed=0, epoch=epoch, augment=True):
            loss, _ = policy_loss(model(b.inputs), b.labels, b.actions)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
        epoch += 1
    correct = total = 0
    with torch.no_grad():
        for b in ds.iter_batches(16, shuffle=True, seed=0, epoch=epoch, augment=False):
            correct += int((model(b.inputs).class_index() == b.labels).sum())
            total += b.size
    assert correct / total > 0.95, correct / total


@pytest.mark.parametrize("per_dim", [False, True])
def test_sample_weights_give_the_weighted_mean_cross_entropy(per_dim):
    g = torch.Generator().manual_seed(0)
    actions = torch.tensor([[-1, 0, 1], [0, 0, -1], [1, 1, 1], [0, -1, 0]])
    labels = torch.tensor([int(((a + 1) * torch.tensor([9, 3, 1])).sum()) for a in actions])
    logits = torch.randn(4, 3, 3, generator=g) if per_dim else torch.randn(4, 27, generator=g)
    out = PolicyOutput(logits)
    cw = torch.rand(3, 3, generator=g) + 0.5 if per_dim else torch.rand(27, generator=g) + 0.5
    plain, _ = policy_loss(out, labels, actions, class_weights=cw)
    ones, _ = policy_loss(out, labels, actions, class_weights=cw, sample_weights=torch.ones(4))
    torch.testing.assert_close(ones, plain)
    # all the weight on window 2: its own (class-weighted) cross-entropy
    only2, _ = policy_loss(out, labels, actions, sample_weights=torch.tensor([0.0, 0.0, 1.0, 0.0]))
    one, _ = policy_loss(PolicyOutput(logits[2:3]), labels[2:3], actions[2:3])
    torch.testing.assert_close(only2, one)
    # window 0 weighted 3x equals window 0 listed three times
    w, _ = policy_loss(out, labels, actions, class_weights=cw, sample_weights=torch.tensor([3.0, 1, 1, 1]))
    idx = torch.tensor([0, 0, 0, 1, 2, 3])
    rep, _ = policy_loss(PolicyOutput(logits[idx]), labels[idx], actions[idx], class_weights=cw)
    torch.testing.assert_close(w, rep)


def _dropout_features(batch: int, **model_kw):
    """(config, model in training mode, per-modality features (B, N, D) that are nowhere zero)."""
    cfg = tiny_model_config("mulsa", "vat", **model_kw)
    model = build_model(cfg, load_pretrained=False).train()
    g = torch.Generator().manual_seed(0)
    xs = [torch.rand(batch, cfg.n_obs, cfg.feature_dim, generator=g) + 0.5 for _ in cfg.modalities]
    torch.manual_seed(1)
    return cfg, model, xs


def test_modality_dropout_zeroes_whole_modalities_in_training_only():
    cfg, model, xs = _dropout_features(200, modality_dropout=0.4)
    ys = model.drop_modalities(xs)
    kept = torch.stack([(y == x).flatten(1).all(1) for x, y in zip(xs, ys, strict=True)], 1)
    zeroed = torch.stack([(y == 0).flatten(1).all(1) for y in ys], 1)
    assert bool((kept ^ zeroed).all())  # a modality is kept whole or zeroed whole
    assert bool(kept.any(1).all())  # every sample keeps at least one modality
    # P(dropped) = 0.4, less the samples whose last modality is restored (0.4^3 / 3 each)
    assert 0.4 - 0.06 < zeroed.float().mean().item() < 0.4 + 0.02
    model.eval()
    assert all(y is x for x, y in zip(xs, model.drop_modalities(xs), strict=True))
    with pytest.raises(ValueError, match=r"modality_dropout must be in \[0, 1\), got 1.0"):
        tiny_model_config("mulsa", "vat", modality_dropout=1.0)


def test_history_dropout_zeroes_a_samples_older_observations_in_training_only():
    cfg, model, xs = _dropout_features(400, history_dropout=0.5)
    ys = model.drop_history(xs)
    for x, y in zip(xs, ys, strict=True):
        assert torch.equal(y[:, -1], x[:, -1])  # the newest observation is always kept
    older_zeroed = torch.stack([(y[:, :-1] == 0).flatten(1).all(1) for y in ys], 1)
    older_kept = torch.stack([(y[:, :-1] == x[:, :-1]).flatten(1).all(1) for x, y in zip(xs, ys, strict=True)], 1)
    # per sample: every modality's history dropped together, or none of it
    assert bool((older_zeroed.all(1) | older_kept.all(1)).all())
    assert 0.5 - 0.08 < older_zeroed.all(1).float().mean().item() < 0.5 + 0.08
    model.eval()
    assert all(y is x for x, y in zip(xs, model.drop_history(xs), strict=True))
    # a one-observation window has no history to drop
    model.train()
    x1 = [torch.rand(4, 1, cfg.feature_dim) for _ in cfg.modalities]
    assert all(y is x for x, y in zip(x1, model.drop_history(x1), strict=True))
    with pytest.raises(ValueError, match=r"history_dropout must be in \[0, 1\), got -0.1"):
        tiny_model_config("mulsa", "vat", history_dropout=-0.1)


def _felt_condition_episodes(n_per_condition: int = 3, contact_from_s: float = 1.5):
    """Tiny packing episodes, back and left flat, whose condition shows only in touch and only
    once the held object touches (recorded load from ``contact_from_s``): one pad's gel
    brightens, the left pad on the left shelf, the right pad on the back one. The action
    labels, the camera and the audio are alike on both conditions."""
    import dataclasses

    eps = []
    for i in range(2 * n_per_condition):
        cond = ("back_flat", "left_flat")[i % 2]
        ep = tiny_episodes(n=1, duration_s=3.0, seed0=i // 2)[0]  # the same streams for both
        left, right = ep.tactile_left.copy(), ep.tactile_right.copy()
        touched = ep.tactile_times >= contact_from_s
        pad = left if cond == "left_flat" else right
        pad[touched] = np.clip(pad[touched].astype(np.int16) + 80, 0, 255).astype(np.uint8)
        load = np.where(ep.action_times >= contact_from_s, 3.0, 0.0)
        eps.append(dataclasses.replace(ep, condition=cond, episode_id=f"{cond}_{i}", tactile_left=left,
                                       tactile_right=right, proprio={**ep.proprio, "load": load}))
    return eps


def test_contact_targets_name_the_base_only_while_the_object_touches():
    from mulsa_drake.learning.dataset import contact_targets
    from mulsa_drake.learning.episode import CONTACT_LOAD

    load = np.array([0.0, CONTACT_LOAD, CONTACT_LOAD + 0.01, 4.0, 0.2])
    k = CONTACT_CONDITIONS["packing"].index("left_flat")
    assert contact_targets("packing", "left_flat", load).tolist() == [-1, -1, k, k, -1]
    assert contact_targets("packing", "no_such_base", load).tolist() == [-1] * 5
    with pytest.raises(ValueError, match="aux_contact_head: task 'pouring' has no contact conditions"):
        tiny_model_config("mulsa", "va", task="pouring", aux_contact_head=True)


def test_aux_contact_head_trains_the_touch_encoder_to_tell_the_shelves_apart():
    """Labels, camera and audio are alike on both shelves, so only the auxiliary contact
    loss asks for the shelf: after training, the tactile head names it at the contact ticks
    and the vision head cannot (no cue); out of training mode the heads are not evaluated."""
    torch.manual_seed(0)
    ds = WindowDataset(_felt_condition_episodes(), tiny_window(), "vat")
    assert ds.has_contact
    cfg = tiny_model_config("mulsa", "vat", aux_contact_head=True)
    model = build_model(cfg, load_pretrained=False)
    model.set_normalization(ds.normalization_stats())
    assert count_parameters(model) == expected_params(cfg)
    b = next(ds.iter_batches(64, shuffle=True, seed=0, augment=False))
    model.train()
    out = model(b.inputs)
    assert out.contact_logits.shape == (b.size, 3, 5)
    action_only, _ = policy_loss(PolicyOutput(out.logits), b.labels, b.actions)
    no_target, _ = policy_loss(out, b.labels, b.actions, contact=torch.full_like(b.contact, -1))
    torch.testing.assert_close(no_target, action_only)  # windows out of contact add nothing
    with_aux, _ = policy_loss(out, b.labels, b.actions, contact=b.contact, aux_contact_weight=2.0)
    hit = b.contact >= 0
    ce = F.cross_entropy(out.contact_logits[hit].flatten(0, 1), b.contact[hit].repeat_interleave(3))
    torch.testing.assert_close(with_aux, action_only + 2.0 * ce)
    with pytest.raises(ValueError, match="no contact targets"):
        policy_loss(out, b.labels, b.actions)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for epoch in range(12):
        for b in ds.iter_batches(32, shuffle=True, seed=0, epoch=epoch, augment=True):
            loss, _ = policy_loss(model(b.inputs), b.labels, b.actions, contact=b.contact)
            opt.zero_grad()
            loss.backward()
            opt.step()
    hits = {m: 0 for m in cfg.modalities}
    total = 0
    with torch.no_grad():
        for b in ds.iter_batches(64, shuffle=False, augment=False):
            out = model(b.inputs)  # still training mode: BatchNorm on batch statistics
            hit = b.contact >= 0
            for i, m in enumerate(cfg.modalities):
                hits[m] += int((out.contact_logits[hit, i].argmax(-1) == b.contact[hit]).sum())
            total += int(hit.sum())
        model.eval()
        assert model(b.inputs).contact_logits is None
    acc = {m: h / total for m, h in hits.items()}
    assert acc["t"] > 0.95, acc
    assert acc["v"] < 0.8 and acc["a"] < 0.8, acc
