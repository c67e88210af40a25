"""The ExelMap network: shapes, gradients, camera projection against av2, prior handling, matcher, losses, I/O."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from av2.geometry.camera.pinhole_camera import PinholeCamera

from exelmap.data.cameras import RING_CAMERAS
from exelmap.model.config import PRESETS, ModelConfig
from exelmap.model.geometry import project_to_cameras
from exelmap.model.losses import Target, layer_losses, match, sigmoid_focal, total_loss
from exelmap.model.network import ModelInputs, build_model, load_model, outputs_to_elements, save_model
from exelmap.model.prior_encoder import PriorEncoder
from tests.helpers import CALIBRATED_LOG

TINY = PRESETS["tiny"]


def rig(b: int, n: int, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    h, w = image_size
    K = torch.tensor([[w * 0.8, 0, w / 2], [0, w * 0.8, h / 2], [0, 0, 1.0]]).expand(b, n, 3, 3).clone()
    poses = []
    for i in range(n):
        yaw = 2 * math.pi * i / n
        rz = torch.tensor([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1.0]])
        pose = torch.eye(4)
        pose[:3, :3] = rz @ torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        pose[:3, 3] = torch.tensor([0.0, 0.0, 1.6])
        poses.append(pose)
    return K, torch.stack(poses).expand(b, n, 4, 4).clone()


def inputs(cfg: ModelConfig, b: int = 2, n: int = 7, m: int = 5, seed: int = 0) -> ModelInputs:
    g = torch.Generator().manual_seed(seed)
    K, poses = rig(b, n, cfg.image_size)
    return ModelInputs(
        images=torch.randn(b, n, 3, *cfg.image_size, generator=g),
        K=K,
        ego_SE3_cam=poses,
        cam_mask=torch.ones(b, n, dtype=torch.bool),
        prior_points=torch.randn(b, m, 3, cfg.num_points, 3, generator=g) * 10,
        prior_types=torch.randint(0, 3, (b, m, 2), generator=g),
        prior_mask=torch.ones(b, m, dtype=torch.bool),
    )


def targets(b: int = 2, t: int = 4, seed: int = 0) -> list[Target]:
    g = torch.Generator().manual_seed(seed)
    topo = torch.zeros(t, t)
    topo[0, 1] = 1
    return [
        Target(
            torch.randn(t, 3, 10, 3, generator=g) * 10,
            torch.tensor([0, 0, 1, 0][:t]),
            torch.randint(0, 3, (t, 2), generator=g),
            torch.tensor([0, 1, 2, 0][:t]),
            topo,
        )
        for _ in range(b)
    ]


def check_outputs(outputs: list[dict], cfg: ModelConfig, b: int) -> None:
    assert len(outputs) == cfg.decoder_layers
    q, p = cfg.num_queries, cfg.num_points
    shapes = {
        "logits": (b, q, cfg.num_classes),
        "points": (b, q, 3, p, 3),
        "types": (b, q, 2, 3),
        "topology": (b, q, q),
        "insert": (b, q),
        "delete": (b, q),
    }
    for out in outputs:
        assert {k: tuple(v.shape) for k, v in out.items()} == shapes
        assert all(torch.isfinite(v).all() for v in out.values())
    c, left, right = outputs[-1]["points"].unbind(2)
    assert torch.allclose(left + right, 2 * c, atol=1e-4)  # left = c + o, right = c − o


def test_tiny_forward_backward_and_every_parameter_learns() -> None:
    torch.manual_seed(0)
    model = build_model(TINY)
    outputs = model(inputs(TINY))
    check_outputs(outputs, TINY, 2)
    loss, terms = total_loss(outputs, targets(), TINY)
    assert set(terms) == {"cls", "reg", "types", "topology", "insert", "delete"} and all(v > 0 for v in terms.values())
    loss.backward()
    groups = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
            group = ".".join(name.split(".")[:2])
            groups[group] = groups.get(group, False) or bool(p.grad.abs().sum() > 0)
    assert all(groups.values()), [g for g, ok in groups.items() if not ok]
    for name in ("backbone", "bev_encoder", "prior_encoder", "decoder"):
        assert any(g.startswith(name) for g in groups)


def test_paper_preset_forward_at_reduced_image_size() -> None:
    torch.manual_seed(0)
    cfg = replace(PRESETS["paper"], image_size=(64, 96))
    model = build_model(cfg)
    n_params = sum(p.numel() for p in model.parameters())
    assert 40e6 < n_params < 60e6  # LaneSegNet-sized
    frozen = [n for n, p in model.backbone.named_parameters() if not p.requires_grad]
    assert any(n.startswith("body.conv1") for n in frozen) and any(n.startswith("body.layer1") for n in frozen)
    assert all(p.requires_grad for n, p in model.backbone.named_parameters() if n.startswith("body.layer2.0.conv"))
    with torch.no_grad():
        outputs = model(inputs(cfg, b=1, m=3))
    check_outputs(outputs, cfg, 1)


def test_projection_matches_av2_for_every_ring_camera(fixtures: Path) -> None:
    log = fixtures / "av2" / "sensor" / "val" / CALIBRATED_LOG
    cams = [PinholeCamera.from_feather(log, name) for name in RING_CAMERAS]
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform([-25, -25, -1], [25, 25, 3], (400, 3)), [[10.0, 0.0, 0.0], [-10, 0, 1]]])
    for cam in cams:
        size = (cam.height_px, cam.width_px)
        K = torch.tensor(cam.intrinsics.K, dtype=torch.float64)[None, None]
        pose = torch.tensor(cam.ego_SE3_cam.transform_matrix, dtype=torch.float64)[None, None]
        ours, valid = project_to_cameras(torch.tensor(points)[:, None], K, pose, size)
        uv, _, ok = cam.project_ego_to_img(points)
        ours_px = ours[0, 0, :, 0].numpy() * [cam.width_px, cam.height_px]
        inside = ok & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width_px) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height_px)
        assert inside.sum() > 5, cam.cam_name
        assert np.array_equal(valid[0, 0, :, 0].numpy(), inside), cam.cam_name
        assert np.allclose(ours_px[inside], uv[inside, :2], atol=1e-6), cam.cam_name


def test_empty_prior_and_ablations_run() -> None:
    torch.manual_seed(0)
    x = inputs(TINY, b=1, m=0)
    for cfg in (
        TINY,
        replace(TINY, prior_mode="none"),
        replace(TINY, prior_mode="queries"),
        replace(TINY, double_cross_attention=False),
    ):
        model = build_model(cfg).eval()
        with torch.no_grad():
            check_outputs(model(x), cfg, 1)
            check_outputs(model(inputs(cfg, b=1, m=4)), cfg, 1)
    assert build_model(replace(TINY, prior_mode="none")).prior_encoder is None
    single = build_model(replace(TINY, double_cross_attention=False))
    assert all(layer.prior is None for layer in single.decoder.layers)
    assert all(layer.prior is not None for layer in single.bev_encoder.layers)


def test_prior_order_does_not_matter() -> None:
    torch.manual_seed(0)
    model = build_model(TINY).eval()
    x = inputs(TINY, b=1, m=6)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    y = ModelInputs(**{**x.__dict__, "prior_points": x.prior_points[:, perm], "prior_types": x.prior_types[:, perm]})
    with torch.no_grad():
        a, b = model(x)[-1], model(y)[-1]
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-4), key
    # Padding is masked: extra masked elements change nothing.
    z = ModelInputs(
        **{
            **x.__dict__,
            "prior_points": torch.cat([x.prior_points, torch.randn(1, 2, 3, 10, 3)], 1),
            "prior_types": torch.cat([x.prior_types, torch.zeros(1, 2, 2, dtype=torch.long)], 1),
            "prior_mask": torch.cat([x.prior_mask, torch.zeros(1, 2, dtype=torch.bool)], 1),
        }
    )
    with torch.no_grad():
        c = model(z)[-1]
    assert torch.allclose(a["logits"], c["logits"], atol=1e-4)


def test_prior_encoding_follows_smerf() -> None:
    enc = PriorEncoder(TINY)
    assert enc.input.in_features == 30 * 32 + 6  # 30 points x (x, y) x 16 frequencies + 2 one-hot types


def test_matcher_on_hand_made_costs() -> None:
    cfg = TINY
    targets_pts = torch.zeros(2, 3, 10, 3)
    targets_pts[1] += 10.0
    t = Target(targets_pts, torch.tensor([0, 1]), torch.zeros(2, 2, dtype=torch.long), torch.zeros(2, dtype=torch.long))
    preds = torch.zeros(3, 3, 10, 3)
    preds[0] += 10.1  # near target 1
    preds[1] += 50.0  # far from both
    preds[2] += 0.1  # near target 0
    logits = torch.zeros(3, 2)
    rows, cols = match(logits, preds, t, cfg)
    assert dict(zip(rows.tolist(), cols.tolist(), strict=True)) == {0: 1, 2: 0}
    logits[1, 1] = float("nan")  # NaN costs are guarded
    rows, _ = match(logits, preds, t, cfg)
    assert len(rows) == 2
    assert (
        len(
            match(
                logits,
                preds,
                Target(
                    torch.zeros(0, 3, 10, 3),
                    torch.zeros(0, dtype=torch.long),
                    torch.zeros(0, 2, dtype=torch.long),
                    torch.zeros(0, dtype=torch.long),
                ),
                cfg,
            )[0]
        )
        == 0
    )


def test_focal_losses_are_normalised_by_matched_targets() -> None:
    cfg = TINY
    q = cfg.num_queries
    out = {
        "logits": torch.zeros(1, q, 2),
        "points": torch.zeros(1, q, 3, 10, 3),
        "types": torch.zeros(1, q, 2, 3),
        "topology": torch.zeros(1, q, q),
        "insert": torch.zeros(1, q),
        "delete": torch.zeros(1, q),
    }
    for n in (0, 1, 3):
        t = Target(
            torch.zeros(n, 3, 10, 3),
            torch.zeros(n, dtype=torch.long),
            torch.zeros(n, 2, dtype=torch.long),
            torch.ones(n, dtype=torch.long),
        )
        losses = layer_losses(out, [t], cfg)
        cls_target = torch.zeros(1, q, 2)
        cls_target[0, :n, 0] = 1  # ties: the solver matches the first queries
        expected = cfg.w_cls * sigmoid_focal(out["logits"], cls_target, 0.25, 2.0).sum() / max(1, n)
        assert torch.isclose(losses["cls"], expected), n
        ins = torch.zeros(1, q)
        ins[0, :n] = 1
        assert torch.isclose(
            losses["insert"], cfg.w_change * sigmoid_focal(out["insert"], ins, 0.25, 2.0).sum() / max(1, n)
        )


def test_save_load_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_model(TINY).eval()
    path = tmp_path / "model.pt"
    save_model(path, model, {"step": 7})
    loaded, checkpoint = load_model(path)
    assert checkpoint["step"] == 7 and loaded.config == TINY
    x = inputs(TINY, b=1)
    with torch.no_grad():
        a, b = model(x)[-1], loaded.eval()(x)[-1]
    assert all(torch.equal(a[k], b[k]) for k in a)
    elements = outputs_to_elements(b)
    assert len(elements) == TINY.num_queries and elements.points.shape == (TINY.num_queries, 3, 10, 3)
    assert np.all((elements.score >= 0) & (elements.score <= 1))


def test_backbone_weights_from_a_torchvision_state_dict(tmp_path: Path) -> None:
    import torchvision

    cfg = replace(TINY, backbone="resnet18", fpn_levels=3)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    model = build_model(cfg, backbone_weights=path)
    assert torch.equal(model.backbone.body["layer3"][0].conv1.weight, reference.layer3[0].conv1.weight)
    torch.save({"not": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a torchvision resnet18 state dict"):
        build_model(cfg, backbone_weights=tmp_path / "bad.pth")
