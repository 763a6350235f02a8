"""NR2-Net: shapes, gradients, Baseline vs Full, sweep direction, online WTA, checkpoints, loss."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from mvs.errors import CheckpointError, ConfigError
from mvs.inference import DepthEstimator, InferenceOptions, OnlineWTA, index_to_depth, sweep_hypotheses
from mvs.io.cams import Camera
from mvs.model import NR2Config, build_model
from mvs.model.checkpoint import (
    OUTPUT_NEUTRAL_KEYS,
    SHIPPED_CHECKPOINT,
    load_model,
    migrate_optimizer_state,
    migrate_state_dict,
    read_checkpoint,
    save_checkpoint,
)
from mvs.model.features import standardize_images
from mvs.model.loss import depth_cross_entropy, depth_to_bin, depth_to_position

TINY = NR2Config(block_size=4)


def _inputs(B: int = 1, V: int = 3, H: int = 16, W: int = 24, D: int = 10, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    images = standardize_images(torch.rand(B, V, 3, H, W, generator=gen) * 255)
    T = torch.eye(4).repeat(B, V - 1, 1, 1)
    T[..., 0, 3] = torch.linspace(2.0, 6.0, V - 1)  # sideways baselines in pixel-depth units
    depths = sweep_hypotheses(torch.full((B,), 1.0), torch.full((B,), 5.0), D, "forward")
    return images, T, depths


def test_forward_shapes_and_parameter_count() -> None:
    torch.manual_seed(0)
    model = build_model(NR2Config())
    images, T, depths = _inputs(D=12)
    logits = model(images, T, depths)
    assert logits.shape == (1, 12, 16, 24)
    assert 200_000 < sum(p.numel() for p in model.parameters()) < 320_000


@pytest.mark.parametrize("non_local_cell", [0, 2, 4])
def test_gradients_reach_every_parameter(non_local_cell: int) -> None:
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(TINY, non_local_cell=non_local_cell)).train()
    images, T, depths = _inputs(D=10)
    gt = torch.full((1, 16, 24), 2.0)
    loss = depth_cross_entropy(model(images, T, depths), gt, depths)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []
    assert any(n.startswith("attention.") for n, _ in model.named_parameters())


def test_baseline_and_full_differ_only_in_the_non_local_parts() -> None:
    full = build_model(NR2Config(non_local=True))
    base = build_model(NR2Config(non_local=False))
    f_shapes = {k: v.shape for k, v in full.state_dict().items()}
    b_shapes = {k: v.shape for k, v in base.state_dict().items()}
    assert set(b_shapes) < set(f_shapes)
    assert all(f_shapes[k] == s for k, s in b_shapes.items())
    extra = sorted(set(f_shapes) - set(b_shapes))
    assert extra and all(k.startswith("attention.") or k.startswith("regularizer.cells.0.conv_a") for k in extra)
    # With the attention module's input gate shut, B(t) stays zero and Full computes exactly the Baseline.
    torch.manual_seed(1)
    base = build_model(dataclasses.replace(TINY, non_local=False))
    full = build_model(TINY)
    full.load_state_dict(base.state_dict(), strict=False)
    with torch.no_grad():
        full.attention.gates.weight.zero_()
        full.attention.gates.bias.fill_(-1e4)
    images, T, depths = _inputs(D=9)
    with torch.no_grad():
        assert torch.allclose(full(images, T, depths), base(images, T, depths), atol=1e-6)
        full.attention.gates.bias.fill_(0.0)
        assert not torch.allclose(full(images, T, depths), base(images, T, depths), atol=1e-4)


def test_sweep_reversal_gives_reversed_hypotheses() -> None:
    fwd = sweep_hypotheses(torch.tensor([0.5]), torch.tensor([8.0]), 16, "forward")
    bwd = sweep_hypotheses(torch.tensor([0.5]), torch.tensor([8.0]), 16, "backward")
    assert torch.equal(bwd, fwd.flip(1))
    assert fwd[0, 0] == pytest.approx(0.5) and bwd[0, 0] == pytest.approx(8.0)
    # The same fractional index maps to the same depth through either order.
    idx = torch.tensor([[[3.25]]])
    assert index_to_depth(idx, fwd).item() == pytest.approx(index_to_depth(15 - idx, bwd).item(), rel=1e-6)
    with pytest.raises(ConfigError, match="sweep"):
        sweep_hypotheses(torch.tensor([1.0]), torch.tensor([2.0]), 4, "sideways")


@pytest.mark.parametrize("radius", [2, 8])
def test_online_wta_equals_full_softmax_on_random_logits(radius: int) -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 37, 5, 7) * 4
    logits[0, 3] += 30  # a winner nearer the first plane than the radius: a window cut at the start
    logits[1, 35] += 30  # and at the end
    wta = OnlineWTA(radius=radius)
    for k in range(logits.shape[1]):
        wta.update(logits[:, k])
    index, conf, lse, refined = wta.result()
    prob = logits.softmax(1)
    assert torch.equal(index, logits.argmax(1))
    assert torch.allclose(conf, prob.max(1).values, atol=1e-5)
    assert torch.allclose(lse, logits.logsumexp(1), atol=1e-5)
    ks = torch.arange(37).view(1, -1, 1, 1).float()
    near = ((ks - index.unsqueeze(1)).abs() <= radius).float()
    expected = (prob * near * ks).sum(1) / (prob * near).sum(1)
    assert torch.allclose(refined, expected, atol=1e-5)
    for r in (0, 1):  # smaller radii from the same kept window
        near = ((ks - index.unsqueeze(1)).abs() <= r).float()
        expected = (prob * near * ks).sum(1) / (prob * near).sum(1)
        assert torch.allclose(wta.refined_index(r), expected, atol=1e-5)
    with pytest.raises(ConfigError, match=f"0..{radius}"):
        wta.refined_index(radius + 1)


def test_online_wta_does_not_overflow() -> None:
    wta = OnlineWTA()
    for value in (1000.0, 1000.0, 999.0):
        wta.update(torch.full((1, 2, 2), value))
    _, conf, lse, _ = wta.result()
    assert torch.isfinite(lse).all() and torch.allclose(conf, torch.full_like(conf, 1 / (2 + np.exp(-1))))


def _camera(tx: float) -> Camera:
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    E = np.eye(4)
    E[0, 3] = tx
    return Camera(K=K, cam_T_world=E, depth_min=1.0, depth_max=5.0)


def test_streaming_estimator_equals_full_volume_softmax() -> None:
    torch.manual_seed(0)
    model = build_model(TINY).eval()
    rng = np.random.default_rng(0)
    est = DepthEstimator(model, InferenceOptions(num_depth=11, precision="fp32", device="cpu", refine_radius=0,
                                                 smoothing="none"))  # the network's volume alone
    for v, tx in enumerate((0.0, -0.2, 0.3)):
        est.add_view(v, rng.integers(0, 255, (16, 24, 3), dtype=np.uint8), _camera(tx))
    streamed = torch.stack([logit for _, logit in est.stream(0, [1, 2], engine="reference")], dim=1)
    fast = torch.stack([logit for _, logit in est.stream(0, [1, 2])], dim=1)  # the options' engine: fast
    assert torch.allclose(fast, streamed, atol=1e-5)
    images = torch.stack([torch.from_numpy(est._images[v]).permute(2, 0, 1) for v in (0, 1, 2)]).unsqueeze(0)
    from mvs.geometry import relative_projection

    T = torch.stack([torch.from_numpy(relative_projection(_camera(tx), _camera(0.0))).float()
                     for tx in (-0.2, 0.3)]).unsqueeze(0)
    with torch.no_grad():
        full = model(standardize_images(images), T, est.hypotheses(0))
    assert torch.allclose(streamed, full, atol=1e-5)
    result = est.estimate(0, [1, 2])
    prob = full.softmax(1)
    expected_depth = est.hypotheses(0)[0][full.argmax(1)[0]]
    assert np.allclose(result.confidence, prob.max(1).values[0].numpy(), atol=1e-5)
    assert np.allclose(result.depth, expected_depth.numpy(), rtol=1e-5)


def test_checkpoint_round_trip_and_mismatch(tmp_path) -> None:
    torch.manual_seed(0)
    model = build_model(TINY)
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, {"note": "test"})
    loaded, meta = load_model(path, expected=TINY)
    assert meta == {"note": "test"}
    pairs = zip(model.state_dict().values(), loaded.state_dict().values(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)
    with pytest.raises(CheckpointError, match="non_local"):
        load_model(path, expected=dataclasses.replace(TINY, non_local=False))
    payload = torch.load(path, weights_only=True)
    payload["config"]["lstm_hidden"] = [8, 8, 8, 8, 8]
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_model(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "missing.pt")


def _legacy_model(cfg: NR2Config) -> torch.nn.Module:
    """The network as it was before the head lost its bias (the layout of earlier checkpoints)."""
    model = build_model(cfg)
    old = model.regularizer.head
    model.regularizer.head = torch.nn.Conv2d(old.in_channels, 1, 3, padding=1)  # same place in module order
    return model


def test_head_bias_is_gone_and_legacy_checkpoints_load_with_the_same_results(tmp_path) -> None:
    assert "regularizer.head.bias" in OUTPUT_NEUTRAL_KEYS
    assert "regularizer.head.bias" not in build_model(TINY).state_dict()
    torch.manual_seed(3)
    legacy = _legacy_model(TINY).eval()
    with torch.no_grad():
        legacy.regularizer.head.bias.fill_(2.5)
    payload = {"format_version": 1, "config": TINY.to_dict(), "state_dict": legacy.state_dict(), "meta": {}}
    torch.save(payload, tmp_path / "legacy.pt")
    model, _ = load_model(tmp_path / "legacy.pt", expected=TINY)
    images, T, depths = _inputs(D=9)
    with torch.no_grad():
        old, new = legacy(images, T, depths), model(images, T, depths)
    # The bias only shifted every plane's logit by one constant: the probabilities are the same.
    assert torch.allclose(old - new, torch.full_like(old, 2.5), atol=1e-5)
    assert torch.allclose(old.softmax(1), new.softmax(1), atol=1e-6)


def test_optimizer_state_of_a_legacy_training_state_is_renumbered() -> None:
    torch.manual_seed(4)
    legacy = _legacy_model(TINY).train()
    opt = torch.optim.Adam(legacy.parameters(), lr=1e-3)
    images, T, depths = _inputs(D=6)
    depth_cross_entropy(legacy(images, T, depths), torch.full((1, 16, 24), 2.0), depths).backward()
    opt.step()
    stored_model, stored_opt = legacy.state_dict(), opt.state_dict()
    model = build_model(TINY).train()
    model.load_state_dict(migrate_state_dict(stored_model), strict=True)
    names = [n for n, _ in model.named_parameters()]
    new_opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    new_opt.load_state_dict(migrate_optimizer_state(stored_opt, stored_model, names))
    legacy_params = dict(legacy.named_parameters())
    for name, param in model.named_parameters():
        assert torch.equal(new_opt.state[param]["exp_avg"], opt.state[legacy_params[name]]["exp_avg"]), name
    # A state of the current layout passes through unchanged.
    assert migrate_optimizer_state(new_opt.state_dict(), model.state_dict(), names) == new_opt.state_dict()


def test_depth_to_bin_and_loss() -> None:
    depths = sweep_hypotheses(torch.tensor([1.0]), torch.tensor([4.0]), 4, "forward")  # inv 1, .75, .5, .25
    gt = torch.tensor([[[1.0, 1 / 0.74, 2.0, 100.0, 0.0]]])
    index, valid = depth_to_bin(gt, depths)
    assert index[0, 0, :3].tolist() == [0, 1, 2]
    assert valid[0, 0].tolist() == [True, True, True, False, False]
    logits = torch.zeros(1, 4, 1, 5)
    assert depth_cross_entropy(logits, gt, depths).item() == pytest.approx(np.log(4))
    index_b, _ = depth_to_bin(gt, depths.flip(1))
    assert index_b[0, 0, :3].tolist() == [3, 2, 1]


def test_two_hot_target_splits_the_mass_between_the_bracketing_planes() -> None:
    depths = sweep_hypotheses(torch.tensor([1.0]), torch.tensor([4.0]), 4, "forward")  # inv 1, .75, .5, .25
    # Exactly on plane 1, a quarter of the way from plane 1 to plane 2, on the last plane, outside the range.
    gt = torch.tensor([[[1 / 0.75, 1 / 0.6875, 4.0, 100.0]]])
    position, valid = depth_to_position(gt, depths)
    assert position[0, 0, :3].tolist() == pytest.approx([1.0, 1.25, 3.0])
    assert valid[0, 0].tolist() == [True, True, True, False]
    logits = torch.randn(1, 4, 1, 4, generator=torch.Generator().manual_seed(0))
    log_prob = torch.log_softmax(logits, dim=1)[0, :, 0]
    per_pixel = [-log_prob[1, 0], -(0.75 * log_prob[1, 1] + 0.25 * log_prob[2, 1]), -log_prob[3, 2]]
    expected = float(torch.stack(per_pixel).mean())
    assert depth_cross_entropy(logits, gt, depths, "two_hot").item() == pytest.approx(expected, rel=1e-6)
    # On a plane the two-hot target is the paper's one-hot target.
    on_plane = gt[..., [0, 2]]
    assert depth_cross_entropy(logits[..., [0, 2]], on_plane, depths, "two_hot").item() == pytest.approx(
        depth_cross_entropy(logits[..., [0, 2]], on_plane, depths, "nearest").item(), rel=1e-6
    )
    with pytest.raises(ConfigError, match="loss target"):
        depth_cross_entropy(logits, gt, depths, "gaussian")


def test_two_hot_optimum_recovers_the_sub_plane_position() -> None:
    """Minimising the two-hot loss puts the distribution's mean on the ground truth's fractional index (the
    nearest-plane loss puts it on the nearest plane): what the sub-plane refinement reads back."""
    depths = sweep_hypotheses(torch.tensor([1.0]), torch.tensor([8.0]), 16, "forward")
    inv = 1.0 / depths[0]
    gt_position = torch.tensor([3.3, 7.5, 10.8])
    gt_inv = inv[0] + (inv[-1] - inv[0]) * gt_position / 15
    gt = (1.0 / gt_inv).view(1, 1, 3)
    planes = torch.arange(16.0).view(1, 16, 1, 1)
    for target, expected in (("two_hot", gt_position), ("nearest", gt_position.round())):
        logits = torch.zeros(1, 16, 1, 3, requires_grad=True)
        opt = torch.optim.Adam([logits], lr=0.1)
        for _ in range(800):
            opt.zero_grad()
            depth_cross_entropy(logits, gt, depths, target).backward()
            opt.step()
        mean = (torch.softmax(logits.detach(), dim=1) * planes).sum(1)[0, 0]
        assert mean.tolist() == pytest.approx(expected.tolist(), abs=0.05), target


def test_config_validation_and_round_trip() -> None:
    cfg = NR2Config(non_local_cell=3, block_size=6)
    assert NR2Config.from_dict(cfg.to_dict()) == cfg
    for bad in ({"non_local_cell": 5}, {"block_size": 7}, {"sweep": "up"}, {"lstm_hidden": (1, 2)}):
        with pytest.raises(ConfigError):
            NR2Config(**bad)
    with pytest.raises(ConfigError, match="unknown"):
        NR2Config.from_dict({"colour": 1})


def test_estimator_sweep_defaults_to_the_model_config() -> None:
    model = build_model(dataclasses.replace(TINY, sweep="backward"))
    est = DepthEstimator(model, InferenceOptions(num_depth=5, precision="fp32", device="cpu"))
    est.add_view(0, np.zeros((16, 24, 3), dtype=np.uint8), _camera(0.0))
    assert est.hypotheses(0)[0, 0].item() == pytest.approx(5.0)
    est = DepthEstimator(model, InferenceOptions(num_depth=5, precision="fp32", device="cpu", sweep="forward"))
    est.add_view(0, np.zeros((16, 24, 3), dtype=np.uint8), _camera(0.0))
    assert est.hypotheses(0)[0, 0].item() == pytest.approx(1.0)


def test_configs_with_removed_fields_load() -> None:
    """Checkpoints written before num_depth and attention_channels were removed keep loading."""
    old = {**TINY.to_dict(), "num_depth": 192, "attention_channels": TINY.lstm_hidden[TINY.non_local_cell]}
    for name in ("feature_stem_channels", "feature_dilations", "view_weight_hidden", "view_weight_channels_per_group"):
        old.pop(name)  # fields added since: their defaults are the values the network had before
    assert NR2Config.from_dict(old) == TINY
    with pytest.raises(ConfigError, match="attention_channels=5 .* lstm_hidden"):
        NR2Config.from_dict({**old, "attention_channels": 5})
    assert not {"num_depth", "attention_channels"} & set(NR2Config().to_dict())
    # The committed Baseline at step 1200 was written with both removed fields (the shipped weights no longer are).
    written = read_checkpoint(Path(__file__).resolve().parents[1] / "training_runs" / "baseline" / "model.pt")["config"]
    assert {"num_depth", "attention_channels"} <= set(written)
    assert NR2Config.from_dict(written) == NR2Config(non_local=False)
    assert NR2Config.from_dict(read_checkpoint(SHIPPED_CHECKPOINT)["config"]) == NR2Config()


def test_the_network_is_composed_of_parts_built_from_the_config() -> None:
    cfg = NR2Config(block_size=6, non_local_cell=2, feature_channels=8, lstm_hidden=(8, 8, 4, 8, 8),
                    feature_stem_channels=4, feature_dilations=(1, 2, 3), view_weight_hidden=6,
                    view_weight_channels_per_group=3)
    model = build_model(cfg)
    assert model.features.out_channels == 8 and model.features.stem[0][0].out_channels == 4
    assert [model.features.stem[2][0].dilation[0], model.features.branch_b[0][0].dilation[0],
            model.features.branch_c[0][0].dilation[0]] == [1, 2, 3]
    assert model.view_weight.conv_in.out_channels == 6 and model.view_weight.norm_in.num_groups == 2
    assert model.attention.out_channels == model.regularizer.block_state_channels == 4
    assert model.attention.scale == model.regularizer.block_state_scale == 4 and model.attention.samples == 3
    images, T, depths = _inputs(D=7)
    assert model(images, T, depths).shape == (1, 7, 16, 24)
    baseline = build_model(dataclasses.replace(cfg, non_local=False))
    assert baseline.attention is None and baseline.regularizer.block_state_channels == 0
    with pytest.raises(ConfigError, match="non-local"):
        type(model)(cfg, model.features, model.view_weight, model.regularizer, None)
    with pytest.raises(ConfigError, match="block size"):
        type(model)(dataclasses.replace(cfg, block_size=4), model.features, model.view_weight, model.regularizer,
                    model.attention)
