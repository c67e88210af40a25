"""The ExelMap network: shapes, gradients, camera projection against av2, prior handling, matcher, losses, I/O."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from av2.geometry.camera.pinhole_camera import PinholeCamera

from exelmap.data.cameras import RING_CAMERAS
from exelmap.data.change import DETECTED, Change
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.errors import UsageError
from exelmap.model.bev_encoder import CameraAttention
from exelmap.model.config import PRESETS, ModelConfig
from exelmap.model.decoder import distinct_top
from exelmap.model.geometry import (
    bev_cell_centers,
    bev_cell_coverage,
    bev_cell_elements,
    bev_cell_targets,
    perspective_stride,
    perspective_targets,
    project_to_cameras,
)
from exelmap.model.losses import (
    Target,
    cell_geometry_loss,
    layer_losses,
    match,
    perspective_loss,
    sigmoid_focal,
    total_loss,
)
from exelmap.model.network import (
    ModelInputs,
    build_model,
    load_model,
    outputs_to_elements,
    reconfigured,
    save_model,
)
from exelmap.model.prior_encoder import PriorEncoder
from exelmap.model.refine import EDGE_RANGE_M, EDGE_SAMPLES, END_RANGE_M, END_SAMPLES, EdgeRefiner, on_ground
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
        prior_kind=torch.randint(0, 2, (b, m), generator=g),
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
        "change": (b, q, len(DETECTED)),
        "valid": (b, q),
    }
    if cfg.selected_queries:
        assert tuple(outputs[0]["cells"].shape) == (b, cfg.bev_h * cfg.bev_w, cfg.num_classes)
    if cfg.cell_geometry:
        cells = (b, cfg.bev_h * cfg.bev_w, cfg.num_classes, 3, p, 3)
        assert tuple(outputs[0]["cell_points"].shape) == cells
    if cfg.w_mask:
        shapes["masks"] = (b, q, cfg.bev_h * cfg.bev_w)
    for out in outputs:
        assert {k: tuple(v.shape) for k, v in out.items() if k not in ("cells", "cell_points")} == shapes
        assert all(torch.isfinite(v.float()).all() for v in out.values())
    c, left, right = outputs[-1]["points"].unbind(2)
    assert torch.allclose(left + right, 2 * c, atol=1e-4)  # left = c + o, right = c − o


def test_tiny_forward_backward_and_every_parameter_learns() -> None:
    torch.manual_seed(0)
    model = build_model(TINY)
    outputs = model(inputs(TINY))
    check_outputs(outputs, TINY, 2)
    loss, terms = total_loss(outputs, targets(), TINY)
    assert set(terms) == {"cls", "reg", "types", "topology", *(c.noun for c in DETECTED)} and all(
        v > 0 for v in terms.values()
    )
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


@pytest.mark.parametrize("backbone", ["tiny", "resnet18"])
def test_the_fpn_can_start_at_the_stride_4_stage(backbone: str) -> None:
    """`fpn_start_level` 2 adds C2 as the finest level: a quarter of the image size, one level more than from C3,
    and the whole network still learns through it."""
    from exelmap.model.backbone import Backbone

    levels = {"tiny": 2, "resnet18": 3}[backbone]
    base = replace(TINY, backbone=backbone, image_size=(64, 96), fpn_levels=levels)
    fine = replace(base, fpn_start_level=2, fpn_levels=levels + 1)
    images = torch.randn(2, 3, 64, 96)
    coarse_maps, fine_maps = Backbone(base)(images), Backbone(fine)(images)
    assert len(fine_maps) == len(coarse_maps) + 1
    assert fine_maps[0].shape[-2:] == (16, 24) and coarse_maps[0].shape[-2:] == (8, 12)
    assert [m.shape for m in fine_maps[1:]] == [m.shape for m in coarse_maps]
    with pytest.raises(ValueError, match="FPN levels"):
        Backbone(replace(fine, fpn_levels=levels))
    with pytest.raises(ValueError, match="fpn_start_level"):
        replace(TINY, fpn_start_level=1).validate()
    if backbone == "tiny":
        torch.manual_seed(0)
        model = build_model(replace(TINY, fpn_start_level=2, fpn_levels=3))
        loss, _ = total_loss(model(inputs(model.config)), targets(), model.config)
        loss.backward()
        assert model.backbone.body.stem[0].weight.grad.abs().sum() > 0
        assert model.backbone.fpn.inner_blocks[0][0].weight.grad.abs().sum() > 0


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
        per_frame = project_to_cameras(torch.tensor(points)[None, :, None], K, pose, size)  # (B, Q, Z, 3) points
        assert torch.equal(per_frame[0], ours) and torch.equal(per_frame[1], valid)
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
        replace(TINY, prior_mode="queries", num_queries=40),
        replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10),
        replace(TINY, selected_queries=10),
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


def test_the_no_image_control_has_no_camera_branch() -> None:
    torch.manual_seed(0)
    cfg = replace(TINY, images=False, prior_mode="queries", num_queries=40, selected_queries=10)
    model = build_model(cfg).eval()
    assert model.backbone is None
    x = inputs(cfg, b=1, m=4)
    with torch.no_grad():
        first = model(x)
        x.images = torch.randn_like(x.images) * 5  # other images: the same output
        second = model(x)
    check_outputs(first, cfg, 1)
    assert all(torch.equal(a[k], b[k]) for a, b in zip(first, second, strict=True) for k in a)
    with pytest.raises(UsageError, match="no backbone"):
        build_model(cfg, Path("weights.pth"))


def test_padding_queries_are_never_matched() -> None:
    """A target matched to a padding slot (logit -10⁴) gave class-loss spikes of hundreds; such slots are left
    out of the matching, and targets beyond the valid queries stay unmatched."""
    torch.manual_seed(0)
    cfg = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10)
    t = targets(b=1, t=4)[0]
    logits = torch.randn(6, 2)
    points = t.points[[0, 1, 2, 3, 0, 1]].clone()  # slots 0-3 sit exactly on the targets
    valid = torch.tensor([False, True, False, True, True, True])
    rows, cols = match(logits, points, t, cfg, valid)
    assert valid[rows].all() and len(rows) == 4
    few = torch.tensor([False, True, False, False, False, False])
    rows, cols = match(logits, points, t, cfg, few)
    assert rows.tolist() == [1] and cols.tolist() == [1]
    model = build_model(cfg)
    outputs = model(inputs(cfg, b=1, m=3))
    assert outputs[-1]["valid"].sum() == 3 + cfg.num_queries - cfg.max_prior_elements
    g = torch.Generator().manual_seed(1)
    many = Target(
        torch.randn(14, 3, 10, 3, generator=g) * 10,
        torch.ones(14, dtype=torch.long),
        torch.zeros(14, 2, dtype=torch.long),
        torch.zeros(14, dtype=torch.long),
    )  # 14 targets, 13 queries
    assert float(layer_losses(outputs[-1], [many], cfg)["cls"].detach()) < 10
    unmasked = {k: v for k, v in outputs[-1].items() if k != "valid"}  # the matching before: a spike
    assert float(layer_losses(unmasked, [many], cfg)["cls"].detach()) > 500


def test_bev_cell_targets_cover_the_elements() -> None:
    cfg = TINY  # 25 x 25 cells of 2 m over ±25 m
    # A crossing 4 m along x (x in [1, 5]) and 6 m across (y in [-3, 3]); a lane along x (x in [-20, -11]) at y 10-13.
    crossing = np.zeros((3, 10, 3))
    crossing[0, :, 1] = crossing[1, :, 1] = crossing[2, :, 1] = np.linspace(-3, 3, 10)
    crossing[0, :, 0], crossing[1, :, 0], crossing[2, :, 0] = 3.0, 5.0, 1.0
    lane = np.zeros((3, 10, 3))
    lane[:, :, 0] = np.linspace(-20, -11, 10)
    lane[0, :, 1], lane[1, :, 1], lane[2, :, 1] = 11.5, 13.0, 10.0
    cells = bev_cell_targets(np.stack([crossing, lane]), np.array([1, 0]), cfg).reshape(2, 25, 25)
    centers = bev_cell_centers(cfg).numpy().reshape(25, 25, 2)
    x, y = centers[..., 0], centers[..., 1]
    # Cells whose square meets the element's rectangle (closed squares: a shared edge counts).
    assert np.array_equal(cells[1] > 0, (np.abs(x - 3) <= 2 + 1) & (np.abs(y) <= 3 + 1))
    assert np.array_equal(cells[0] > 0, (x >= -21) & (x <= -10) & (y >= 9) & (y <= 14))
    assert bev_cell_targets(np.zeros((0, 3, 10, 3)), np.zeros(0, int), cfg).sum() == 0
    # Which element covers each cell: a second crossing shifted 2 m along x overlaps the first; a cell covered by
    # both belongs to the one whose centre is nearer.
    shifted = crossing.copy()
    shifted[..., 0] += 2.0
    covering = bev_cell_elements(np.stack([crossing, lane, shifted]), np.array([1, 0, 1]), cfg).reshape(2, 25, 25)
    assert np.array_equal(covering[0] >= 0, cells[0] > 0) and set(np.unique(covering[0])) == {-1, 1}
    both = (np.abs(x - 3) <= 3) & (np.abs(x - 5) <= 3) & (np.abs(y) <= 4)
    assert both.sum() > 0
    assert np.array_equal(covering[1][both], np.where(np.abs(x - 3) < np.abs(x - 5), 0, 2)[both])
    assert set(np.unique(covering[1][~both])) == {-1, 0, 2}


def test_selected_queries_start_at_the_top_cells_and_learn() -> None:
    torch.manual_seed(0)
    cfg = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10)
    model = build_model(cfg)
    # Peak the cell head at chosen central cells (the moved shapes stay inside the field of view): lanes at row 12,
    # crossings at row 13, columns 10-14.
    chosen = {0: [12 * 25 + c for c in range(10, 15)], 1: [13 * 25 + c for c in range(10, 15)]}
    peak = torch.full((cfg.bev_h * cfg.bev_w, 2), -10.0)
    for k, index in chosen.items():
        peak[index, k] = 10.0 + torch.arange(5.0, 0, -1)
    hook = model.decoder.cell_cls.register_forward_hook(lambda module, args, out: out * 0 + peak)
    outputs = model(inputs(cfg, b=2, m=0))
    check_outputs(outputs, cfg, 2)
    # The regression heads start at zero, so the first layer's centerlines are the moved reference shapes.
    start = outputs[0]["points"][:, -10:, 0, :, :2].mean(2)
    centers = bev_cell_centers(cfg)
    assert torch.allclose(start, centers[chosen[0] + chosen[1]].expand(2, -1, -1), atol=1e-4)
    # A prior crossing over the best crossing cell (x 2, y -4) takes it and its neighbours out of the selection;
    # a prior lane there (sample 1) does not.
    x = inputs(cfg, b=2, m=1)
    square = torch.tensor([[1.0, -5.0], [3.0, -5.0], [3.0, -3.0], [1.0, -3.0]])
    x.prior_points[:] = 0
    x.prior_points[:, 0, 1, :, :2] = torch.linspace(0, 1, 10)[:, None] * (square[1] - square[0]) + square[0]
    x.prior_points[:, 0, 2, :, :2] = torch.linspace(0, 1, 10)[:, None] * (square[2] - square[3]) + square[3]
    x.prior_kind[:] = torch.tensor([[1], [0]])
    with torch.no_grad():
        start = model(x)[0]["points"][:, -5:, 0, :, :2].mean(2)
    near = (start[0, :, None] - centers[None, [13 * 25 + c for c in (9, 10, 11)]]).abs().amax(-1).min(-1).values
    assert torch.all(near > 1.0)
    assert torch.allclose(start[1], centers[chosen[1]], atol=1e-4)
    hook.remove()
    # Prior slots without a prior element are padding: never a detection, and they change nothing else.
    x = inputs(cfg, b=1, m=4)
    x.prior_mask[:, 2:] = False
    trimmed = ModelInputs(**{k: v[:, :2] if k.startswith("prior_") else v for k, v in x.__dict__.items()})
    model.eval()
    with torch.no_grad():
        padded, short = model(x), model(trimmed)
    assert all(torch.all(out["logits"][:, 2:30] == -1e4) for out in padded)
    assert torch.allclose(padded[-1]["logits"][:, 30:], short[-1]["logits"][:, 30:], atol=1e-4)
    loss, terms = total_loss(model(inputs(cfg, b=2, m=4)), targets_with_cells(cfg), cfg)
    assert terms["bev"] > 0
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.decoder.cell_cls.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.decoder.cell_content.parameters())


def test_the_one_to_many_group_trains_the_selected_queries_on_every_element() -> None:
    """`aux_repeat`: in training, the selected queries are decoded again, `aux_repeat` times over, at the top cells
    with no prior cell left out, apart from the main queries (which they leave exactly as they were), and matched
    to every target repeated; not made at inference."""
    torch.manual_seed(0)
    base = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10, dropout=0.0)
    cfg = replace(base, aux_repeat=3)
    with pytest.raises(ValueError, match="aux_repeat"):
        replace(TINY, aux_repeat=2).validate()
    model = build_model(cfg)
    plain = build_model(base)
    plain.load_state_dict(model.state_dict())  # the group adds no parameters
    x = inputs(cfg, b=2, m=4)
    outputs, reference = model(x), plain(x)
    assert len(outputs) == cfg.decoder_layers
    for out, ref in zip(outputs, reference, strict=True):
        assert out["aux_logits"].shape == (2, 30, cfg.num_classes)
        assert out["aux_points"].shape == (2, 30, 3, cfg.num_points, 3)
        assert out["aux_types"].shape == (2, 30, 2, cfg.num_boundary_types)
        assert not {"aux_change", "aux_topology", "aux_valid"} & set(out)
        assert all(torch.equal(out[k], ref[k]) for k in ref)  # the main queries never see the group
    # The group's first references (the regression heads start at zero): the class's 5 selected shapes, 3 times
    # over, at its top 15 cells, and a prior crossing over some of them takes none out (it does for the main ones).
    chosen = {k: [r * 25 + c for r in range(10 + 3 * k, 13 + 3 * k) for c in range(10, 15)] for k in (0, 1)}
    peak = torch.full((cfg.bev_h * cfg.bev_w, 2), -10.0)
    for k, index in chosen.items():
        peak[index, k] = 20.0 - torch.arange(15.0)
    hook = model.decoder.cell_cls.register_forward_hook(lambda module, args, out: out * 0 + peak)
    centers = bev_cell_centers(cfg)
    x = inputs(cfg, b=1, m=1)
    square = torch.tensor([[1.0, -5.0], [3.0, -5.0], [3.0, -3.0], [1.0, -3.0]])  # cells 13 * 25 + 9 ... 11
    x.prior_points[:] = 0
    x.prior_points[:, 0, 1, :, :2] = torch.linspace(0, 1, 10)[:, None] * (square[1] - square[0]) + square[0]
    x.prior_points[:, 0, 2, :, :2] = torch.linspace(0, 1, 10)[:, None] * (square[2] - square[3]) + square[3]
    x.prior_kind[:] = 1
    with torch.no_grad():
        first = model(x)[0]
    start = first["aux_points"][0, :, 0, :, :2].mean(1)
    assert torch.allclose(start, centers[chosen[0] + chosen[1]], atol=1e-4)
    main = first["points"][0, -5:, 0, :, :2].mean(1)
    covered = centers[[13 * 25 + c for c in (9, 10, 11)]]
    assert torch.all((main[:, None] - covered[None]).abs().amax(-1).min(-1).values > 1.0)
    assert (start[15:, None] - covered[None, 1:]).abs().amax(-1).min(0).values.max() < 1e-4  # chosen ones kept
    hook.remove()
    ts = targets_with_cells(cfg)
    loss, terms = total_loss(outputs, ts, cfg)
    plain_loss, plain_terms = total_loss(reference, ts, base)
    assert "aux" in terms and "aux" not in plain_terms and terms["aux"] > 0
    assert torch.allclose(loss - plain_loss, loss.new_tensor(terms["aux"] * cfg.decoder_layers), rtol=1e-4)
    loss.backward()
    assert model.decoder.query.weight.grad[-10:].abs().sum() > 0
    model.eval()
    with torch.no_grad():
        assert not any(k.startswith("aux_") for out in model(x) for k in out)


def targets_with_cells(cfg: ModelConfig) -> list[Target]:
    out = []
    for t in targets():
        painted = torch.nonzero(t.change != 2)[:, 0]
        covering = torch.from_numpy(bev_cell_elements(t.points[painted].numpy(), t.kind[painted].numpy(), cfg))
        elements = torch.where(covering >= 0, painted[covering.clamp(min=0)], -1)
        out.append(replace(t, cells=(covering >= 0).float(), cell_elements=elements))
    return out


def test_selected_queries_start_from_the_elements_regressed_at_their_cells() -> None:
    torch.manual_seed(0)
    cfg = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10, cell_geometry=True)
    model = build_model(cfg)
    outputs = model(inputs(cfg, b=2, m=3))
    check_outputs(outputs, cfg, 2)
    cell_points = outputs[0]["cell_points"]
    # The regression heads start at zero, so the first layer's selected queries are elements regressed at cells
    # of their class (class 0's five first): each equals the regressed element of some cell (clamped to the field
    # of view as every reference is).
    lo = torch.tensor([-cfg.fov_x, -cfg.fov_y, cfg.z_range[0]])
    hi = torch.tensor([cfg.fov_x, cfg.fov_y, cfg.z_range[1]])
    for b in range(2):
        for j in range(10):
            start = outputs[0]["points"][b, 30 + j].detach()
            candidates = cell_points[b, :, j // 5].detach()
            clamped = candidates[:, 0].clamp(lo, hi)
            candidates = torch.stack(
                [clamped, candidates[:, 1] - candidates[:, 0] + clamped, candidates[:, 2] - candidates[:, 0] + clamped],
                1,
            )
            assert (candidates - start).abs().flatten(1).amax(1).min() < 1e-3
    ts = targets_with_cells(cfg)
    loss, terms = total_loss(outputs, ts, cfg)
    assert terms["cell_reg"] > 0
    loss.backward()
    assert model.decoder.cell_reg[-1].weight.grad.abs().sum() > 0
    # The cell term is the L1 of the covered cells' regressed elements against their covering elements.
    perfect = cell_points.detach().clone()
    for b, t in enumerate(ts):
        k, cell = torch.nonzero(t.cell_elements >= 0, as_tuple=True)
        perfect[b, cell, k] = t.points[t.cell_elements[k, cell]]
    assert float(cell_geometry_loss(perfect, ts, cfg)) == 0
    assert float(cell_geometry_loss(perfect + 1, ts, cfg)) == pytest.approx(cfg.w_reg * 3 * cfg.num_points * 3)
    # The cell head is a readout: its term alone trains the head, not the BEV features (docs/benchmarks.md).
    model.zero_grad()
    cell_geometry_loss(model(inputs(cfg, b=2, m=3))[0]["cell_points"], ts, cfg).backward()
    assert model.decoder.cell_reg[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None or not p.grad.any() for p in model.bev_encoder.parameters())
    with pytest.raises(ValueError, match="cell_geometry needs selected_queries"):
        replace(TINY, cell_geometry=True).validate()
    with pytest.raises(ValueError, match="cell_nms_m"):
        replace(cfg, cell_geometry=False, cell_nms_m=2.0).validate()
    # With suppression, the selected queries of a class start from elements whose centres lie apart.
    model = build_model(replace(cfg, cell_nms_m=2.0))
    with torch.no_grad():
        start = model(inputs(cfg, b=2, m=3))[0]["points"][:, 30:, 0, :, :2].mean(2)  # (B, 10, 2)
    for k in range(2):
        part = start[:, 5 * k : 5 * (k + 1)]
        apart = (part[:, :, None] - part[:, None]).norm(dim=-1) + 100 * torch.eye(5)
        assert float(apart.min()) >= 2.0 - 1e-3


def test_instance_masks_learn_the_share_of_each_cell_their_element_covers() -> None:
    cfg = replace(TINY, w_mask=3.0)  # 25 x 25 cells of 2 m over ±25 m: cell (12, 12) spans x, y in [-1, 1]
    # A crossing over x in [-1, 2], y in [-1, 1]: the whole of cell (12, 12) and half of cell (13, 12).
    crossing = np.zeros((3, 10, 3))
    crossing[:, :, 0] = np.linspace(-1, 2, 10)
    crossing[0, :, 1], crossing[1, :, 1], crossing[2, :, 1] = 0.0, 1.0, -1.0
    coverage = bev_cell_coverage(np.stack([crossing, crossing + [30.0, 0.0, 0.0]]), cfg)
    assert coverage.shape == (2, 625) and coverage[0, 12 * 25 + 12] == pytest.approx(1.0, abs=1e-5)
    assert coverage[0, 13 * 25 + 12] == pytest.approx(0.5, abs=1e-5) and coverage[0].sum() == pytest.approx(
        1.5, abs=1e-5
    )
    assert coverage[1].sum() == 0  # outside the field of view
    assert bev_cell_coverage(np.zeros((0, 3, 10, 3)), cfg).shape == (0, 625)
    # The network: a mask per query and layer, and every mask head learns.
    torch.manual_seed(0)
    model = build_model(cfg)
    outputs = model(inputs(cfg))
    check_outputs(outputs, cfg, 2)
    ts = [replace(t, coverage=torch.from_numpy(bev_cell_coverage(t.points.numpy(), cfg))) for t in targets()]
    loss, terms = total_loss(outputs, ts, cfg)
    assert terms["mask"] > 0
    loss.backward()
    assert all(heads.mask[-1].weight.grad.abs().sum() > 0 for heads in model.decoder.heads)
    with pytest.raises(ValueError, match="lack mask coverage"):
        total_loss(model(inputs(cfg)), targets(), cfg)
    # Known answers, one element matched to query 0: a mask equal to its coverage costs nothing but the
    # cross-entropy of the half-covered cell, logits 0 cost log 2 + the dice term, and a deleted element (which the
    # cameras do not see) costs nothing.
    q, hw = cfg.num_queries, 625
    target = Target(
        torch.from_numpy(crossing[None]).float(),
        torch.tensor([1]),
        torch.zeros(1, 2, dtype=torch.long),
        torch.tensor([0]),
        coverage=torch.from_numpy(coverage[:1]),
    )
    out = {
        "logits": torch.full((1, q, 2), -10.0),
        "points": torch.full((1, q, 3, 10, 3), 40.0),
        "types": torch.zeros(1, q, 2, 3),
        "topology": torch.zeros(1, q, q),
        "change": torch.zeros(1, q, len(DETECTED)),
        "masks": torch.zeros(1, q, hw),
    }
    out["points"][0, 0] = target.points[0]
    out["logits"][0, 0, 1] = 10.0
    dice = 1 - (2 * 0.5 * 1.5 + 1) / (0.5 * hw + 1.5 + 1)
    assert float(layer_losses(out, [target], cfg)["mask"]) == pytest.approx(3.0 * (math.log(2) + dice), rel=1e-5)
    cover = target.coverage[0]
    out["masks"][0, 0] = torch.where(cover > 0.75, 30.0, torch.where(cover > 0.25, 0.0, -30.0))
    bce_half = math.log(2) / hw  # the half-covered cell at logit 0: cross-entropy log 2, averaged over the cells
    dice = 1 - (2 * (1 + 0.25) + 1) / ((1 + 0.5) + 1.5 + 1)
    assert float(layer_losses(out, [target], cfg)["mask"]) == pytest.approx(3.0 * (bce_half + dice), rel=1e-4)
    deleted = replace(target, change=torch.tensor([int(Change.DELETED)]))
    assert float(layer_losses(out, [deleted], cfg)["mask"]) == 0
    # Off by default: no mask head, so older checkpoints load unchanged.
    assert not any("mask" in name for name, _ in build_model(TINY).named_parameters())
    with pytest.raises(ValueError, match="w_mask"):
        replace(TINY, w_mask=-1.0).validate()


def test_distinct_top_cells_suppress_their_neighbours() -> None:
    score = torch.tensor([5.0, 4, 3, 2, 1, float("-inf")])[None, :, None]
    centres = torch.tensor([[0.0, 0], [0.5, 0], [10, 0], [10.2, 0], [20, 0], [40, 0]])[None, :, None]
    assert distinct_top(score, centres, 3, 2.0)[0, :, 0].tolist() == [0, 2, 4]
    assert distinct_top(score, centres, 6, 2.0)[0, :, 0].tolist() == [0, 2, 4, 1, 3, 5]
    assert distinct_top(score, centres, 3, 0.1)[0, :, 0].tolist() == [0, 1, 2]  # nothing near: the plain top


def test_prior_order_does_not_matter() -> None:
    torch.manual_seed(0)
    model = build_model(TINY).eval()
    x = inputs(TINY, b=1, m=6)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    y = ModelInputs(
        **{
            **x.__dict__,
            "prior_points": x.prior_points[:, perm],
            "prior_types": x.prior_types[:, perm],
            "prior_kind": x.prior_kind[:, perm],
        }
    )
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
            "prior_kind": torch.cat([x.prior_kind, torch.ones(1, 2, dtype=torch.long)], 1),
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


def test_losses_are_normalised_by_matched_targets() -> None:
    cfg = TINY
    q = cfg.num_queries
    out = {
        "logits": torch.zeros(1, q, 2),
        "points": torch.zeros(1, q, 3, 10, 3),
        "types": torch.zeros(1, q, 2, 3),
        "topology": torch.zeros(1, q, q),
        "change": torch.zeros(1, q, len(DETECTED)),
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
        # Change heads: cross-entropy over all queries (logits 0: log 2 each), divided by the matched count.
        for c in DETECTED:
            assert torch.isclose(losses[c.noun], torch.tensor(cfg.w_change * q * math.log(2) / max(1, n)))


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
    elements = outputs_to_elements(b, TINY)
    assert len(elements) == TINY.num_queries and elements.points.shape == (TINY.num_queries, 3, 10, 3)
    assert np.all((elements.score >= 0) & (elements.score <= 1))


def test_flag_threshold_moves_the_flag_to_the_head_probability_it_names() -> None:
    torch.manual_seed(0)
    model = build_model(TINY).eval()
    with torch.no_grad():
        out = model(inputs(TINY, b=1))[-1]
    head = out["change"].sigmoid().reshape(-1, len(DETECTED)).numpy()
    assert np.allclose(outputs_to_elements(out, TINY).p_change, head, atol=1e-6)  # 0.5: the head's own probability
    k = Change.INSERTED.column
    ranked = np.sort(head[:, k])
    half = len(ranked) // 2
    assert ranked[half] - ranked[half - 1] > 1e-5  # a threshold between the two middle queries
    t = float(ranked[half - 1] + ranked[half]) / 2
    moved = outputs_to_elements(out, replace(TINY, insert_flag_threshold=t))
    assert np.array_equal(moved.flagged(Change.INSERTED), head[:, k] >= t)
    assert moved.flagged(Change.INSERTED).sum() == len(ranked) - half
    others = [c.column for c in DETECTED if c is not Change.INSERTED]
    assert np.allclose(moved.p_change[:, others], head[:, others], atol=1e-6)
    for bad in (0.0, 1.0, float("nan"), -0.2):
        with pytest.raises(ValueError, match="insertion: the flag threshold"):
            replace(TINY, insert_flag_threshold=bad).validate()
    with pytest.raises(ValueError, match="deletion: the positive weight"):
        replace(TINY, delete_pos_weight=0.0).validate()


def test_a_prior_element_keeps_its_kind_in_the_predictions() -> None:
    cfg = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10)
    b, q, p = 1, cfg.num_queries, cfg.num_points
    logits = torch.full((b, q, cfg.num_classes), -3.0)
    logits[..., PED_CROSSING] = 2.0  # every query reads as a crossing
    logits[0, 0, LANE] = -1.0  # slot 0: a lane of the stale map, its lane probability low
    out = {
        "logits": logits,
        "change": torch.zeros(b, q, len(DETECTED)),
        "types": torch.zeros(b, q, 2, cfg.num_boundary_types),
        "points": torch.zeros(b, q, 3, p, 3),
    }
    prior_kind = torch.tensor([[LANE, PED_CROSSING, LANE]])
    prior_mask = torch.tensor([[True, True, False]])  # slot 2: padding
    plain = outputs_to_elements(out, cfg)
    judged = outputs_to_elements(out, cfg, prior_kind, prior_mask)
    assert (plain.kind == PED_CROSSING).all()
    assert judged.kind[0] == LANE and np.isclose(judged.score[0], torch.sigmoid(torch.tensor(-1.0)).item())
    assert np.array_equal(judged.kind[1:], plain.kind[1:]) and np.array_equal(judged.score[1:], plain.score[1:])
    # Without prior slots (the prior read by cross-attention) every query is classed by its own head.
    attended = outputs_to_elements(out, replace(cfg, prior_mode="cross_attention"), prior_kind, prior_mask)
    assert np.array_equal(attended.kind, plain.kind)


def test_backbone_weights_from_a_torchvision_state_dict(tmp_path: Path) -> None:
    import torchvision

    cfg = replace(TINY, backbone="resnet18", fpn_levels=3)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    model = build_model(cfg, backbone_weights=path)
    assert torch.equal(model.backbone.body["layer3"][0].conv1.weight, reference.layer3[0].conv1.weight)
    torch.save({"not": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(UsageError, match="not a torchvision resnet18 state dict"):
        build_model(cfg, backbone_weights=tmp_path / "bad.pth")
    torch.save({"conv1.weight": Path("payload")}, tmp_path / "pickled.pth")  # more than tensors: never unpickled
    with pytest.raises(UsageError, match="not a readable torchvision state dict"):
        build_model(cfg, backbone_weights=tmp_path / "pickled.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(UsageError, match="not a readable torchvision state dict"):
        build_model(cfg, backbone_weights=tmp_path / "empty.pth")


def ground_points(cfg: ModelConfig, K: np.ndarray, ego_SE3_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each perspective grid cell's centre ray meets the road z = 0 (ego x, y; `(h, w, 2)`), and whether it
    meets it ahead of the camera `(h, w)`: the reference the projected outlines are checked against."""
    s = perspective_stride(cfg)
    v, u = np.mgrid[0 : cfg.image_size[0] // s, 0 : cfg.image_size[1] // s]
    pixels = np.stack([(u + 0.5) * s, (v + 0.5) * s, np.ones(u.shape)], -1)
    rays = pixels @ np.linalg.inv(K).T @ ego_SE3_cam[:3, :3].T
    down = rays[..., 2] < 0
    t = np.where(down, -ego_SE3_cam[2, 3] / np.where(down, rays[..., 2], -1.0), 0.0)
    return ego_SE3_cam[:2, 3] + t[..., None] * rays[..., :2], down


def test_perspective_targets_fill_the_pixels_whose_ground_lies_inside_an_element() -> None:
    cfg = replace(TINY, image_size=(192, 256), w_perspective=1.0)  # a 48 x 64 grid of 4-pixel cells
    K, poses = (x[0].numpy().astype(np.float64) for x in rig(1, 2, cfg.image_size))  # 0 ahead, 1 behind; 1.6 m up
    # On the road (z = 0): a crossing ahead, x in [6, 9], y in [-4, 4] (walking along y), and a lane from 10 m
    # behind the ego to 20 m ahead, y in [-6, -4.5], that passes under the cameras (clipped at the near plane).
    crossing = np.zeros((3, 10, 3))
    crossing[:, :, 1] = np.linspace(-4, 4, 10)
    crossing[0, :, 0], crossing[1, :, 0], crossing[2, :, 0] = 7.5, 6.0, 9.0
    lane = np.zeros((3, 10, 3))
    lane[:, :, 0] = np.linspace(-10, 20, 10)
    lane[0, :, 1], lane[1, :, 1], lane[2, :, 1] = -5.25, -4.5, -6.0
    masks, valid = perspective_targets(np.stack([crossing, lane]), np.array([1, 0]), K, poses, cfg)
    assert masks.shape == (2, 2, 48, 64) and valid.shape == (2, 48, 64) and set(np.unique(masks)) <= {0.0, 1.0}
    for cam in range(2):
        ground, down = ground_points(cfg, K[cam], poses[cam])
        x, y = ground[..., 0], ground[..., 1]
        reference = {  # the cells whose centre ray meets the element on the road
            1: down & (x >= 6) & (x <= 9) & (np.abs(y) <= 4),
            0: down & (x >= -10) & (x <= 20) & (y >= -6) & (y <= -4.5),
        }
        for k, ref in reference.items():
            # Exact but on the outline's own cells: a 4-pixel cell spans up to metres of road far ahead.
            padded = np.pad(ref, 1, mode="edge")
            shifted = [
                padded[1 + i : 1 + i + ref.shape[0], 1 + j : 1 + j + ref.shape[1]]
                for i in (-1, 0, 1)
                for j in (-1, 0, 1)
            ]
            boundary = np.any([a != ref for a in shifted], axis=0)
            assert ref.sum() > 10 or (cam, k) == (1, 1)
            assert np.array_equal(masks[cam, k][~boundary] > 0, ref[~boundary])
        # Pixels whose road lies beyond the field of view less 1 m are not learnt from; the sky is (nothing there).
        far = down & ((np.abs(x) > 24.5) | (np.abs(y) > 24.5))
        near = down & (np.abs(x) < 23.5) & (np.abs(y) < 23.5)
        assert not valid[cam][far].any() and valid[cam][near | ~down].all() and far.any() and near.any()
    assert masks[1, 1].sum() == 0 and masks[1, 0].sum() > 10  # the camera behind sees the lane, not the crossing
    empty, everywhere = perspective_targets(np.zeros((0, 3, 10, 3)), np.zeros(0, np.int64), K, poses, cfg)
    assert empty.sum() == 0 and everywhere.shape == (2, 48, 64)


def test_perspective_supervision_trains_the_camera_features() -> None:
    cfg = replace(TINY, w_perspective=1.0)
    with pytest.raises(ValueError, match="w_perspective"):
        replace(cfg, images=False).validate()
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = inputs(cfg)
    outputs = model(batch)
    h, w = (n // perspective_stride(cfg) for n in cfg.image_size)
    assert tuple(outputs[0]["perspective"].shape) == (2, 7, cfg.num_classes, h, w)
    K, poses = batch.K[0].numpy().astype(np.float64), batch.ego_SE3_cam[0].numpy().astype(np.float64)
    ts = []
    for t in targets():
        masks, valid = perspective_targets(t.points.numpy(), t.kind.numpy(), K, poses, cfg)
        ts.append(replace(t, perspective=torch.from_numpy(masks), perspective_valid=torch.from_numpy(valid)))
    loss, terms = total_loss(outputs, ts, cfg)
    assert terms["perspective"] > 0
    loss.backward()
    assert model.backbone.body.stem[0].weight.grad.abs().sum() > 0 and model.perspective[-1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="lack perspective masks"):
        total_loss(model(batch), targets(), cfg)
    # Known answers on one camera of one sample: logits 0 cost log 2 + dice; exact logits cost about nothing; the
    # pixels not learnt from cost nothing, and a sample's padded cameras are not read.
    truth = torch.zeros(1, 2, h, w)
    truth[0, 1, :4, :4] = 1
    valid = torch.ones(1, h, w, dtype=torch.bool)
    target = replace(ts[0], perspective=truth, perspective_valid=valid)
    zero = torch.zeros(1, 3, 2, h, w)
    dice = np.mean([1 - 1 / (0.5 * h * w + 1), 1 - (2 * 0.5 * 16 + 1) / (0.5 * h * w + 16 + 1)])
    assert float(perspective_loss(zero, [target], cfg)) == pytest.approx(math.log(2) + dice, rel=1e-5)
    exact = zero.clone()
    exact[0, 0] = torch.where(truth[0] > 0, 30.0, -30.0)
    exact[0, 1:] = float("nan")  # padded cameras
    assert float(perspective_loss(exact, [target], cfg)) == pytest.approx(0.0, abs=1e-6)
    masked = replace(target, perspective_valid=torch.zeros(1, h, w, dtype=torch.bool))
    assert float(perspective_loss(zero, [masked], cfg)) == pytest.approx(0.0, abs=1e-6)
    # Off by default: no head, so older checkpoints load unchanged; and none at inference.
    assert model.eval()(batch)[0].get("perspective") is None
    assert not any(name.startswith("perspective") for name, _ in build_model(TINY).named_parameters())


def test_camera_attention_averages_over_the_cameras_that_see_each_query() -> None:
    torch.manual_seed(0)
    attn = CameraAttention(8, 2, 1, 2, 2).eval()
    with torch.no_grad():  # attention weights that depend on the query, so that the rebatching is checked
        attn.weights.weight.normal_()
    b, n, q = 1, 3, 4
    feats = [torch.randn(b * n, 8, 6, 10)]
    query = torch.randn(b, q, 8)
    ref = torch.rand(b, n, q, 2, 2)
    valid = torch.zeros(b, n, q, 2, dtype=torch.bool)
    valid[0, 0, 1] = True  # query 1: camera 0 only
    valid[0, 1, 2, 0] = valid[0, 2, 2, 1] = True  # query 2: one point in camera 1, the other in camera 2
    # query 0 and 3: no camera sees them
    out = attn.cameras(query, feats, ref, valid)
    scale = torch.tensor([[1 / 10, 1 / 6]])

    def alone(cam: int, k: int) -> torch.Tensor:
        return attn(
            query[:, k : k + 1], [feats[0][cam : cam + 1]], ref[:, cam, k : k + 1], scale, valid[:, cam, k : k + 1]
        )

    assert torch.equal(out[0, 0], torch.zeros(8)) and torch.equal(out[0, 3], torch.zeros(8))
    assert torch.allclose(out[0, 1], alone(0, 1)[0, 0], atol=1e-6)
    assert torch.allclose(out[0, 2], (alone(1, 2) + alone(2, 2))[0, 0] / 2, atol=1e-6)


def test_decoder_image_attention_reads_the_pixels_at_the_queries_points() -> None:
    # No BEV encoder layer: the decoder's image attention is then the only path from the pixels to the outputs.
    cfg = replace(TINY, decoder_image_points=2, encoder_layers=0)
    with pytest.raises(ValueError, match="decoder_image_points"):
        replace(cfg, images=False).validate()
    for with_images in (True, False):
        torch.manual_seed(0)
        model = build_model(cfg if with_images else replace(cfg, decoder_image_points=0)).eval()
        batch = inputs(cfg)
        batch.images.requires_grad_(True)
        outputs = model(batch)
        check_outputs(outputs, cfg, 2)
        outputs[-1]["logits"].sum().backward()
        grad = batch.images.grad
        assert (grad is not None and grad.abs().sum() > 0) == with_images
    # A frame whose cameras are all absent gets the same outputs as with no image attention at all.
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batch = inputs(cfg, b=1)
    blind = ModelInputs(**{**batch.__dict__, "cam_mask": torch.zeros(1, 7, dtype=torch.bool)})
    with torch.no_grad():
        seen, unseen = model(batch)[-1]["logits"], model(blind)[-1]["logits"]
        for layer in model.decoder.layers:
            layer.image_attn = None
        plain = model(blind)[-1]["logits"]
    assert not torch.allclose(seen, unseen)
    # With no camera the attention adds zero, and the (initial) layer norm of the layer-normed queries is the identity.
    assert torch.allclose(unseen, plain, atol=1e-4)


def ground_image(cfg: ModelConfig, paint: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> tuple[torch.Tensor, ...]:
    """One forward camera 1.6 m over flat ground (z = 0), and its `(3, H, W)` image: `paint(x, y)` of each pixel's
    ground point in every channel (0 above the horizon); with its K and pose as `rig` makes them."""
    K, poses = rig(1, 1, cfg.image_size)
    h, w = cfg.image_size
    v, u = np.mgrid[0:h, 0:w] + 0.5  # pixel centres, as grid_sample reads them
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K[0, 0].numpy()).T @ poses[0, 0, :3, :3].numpy().T
    down = rays[..., 2] < -1e-6
    t = np.where(down, 1.6 / np.where(down, -rays[..., 2], 1.0), 0.0)
    value = np.where(down, paint(t * rays[..., 0], t * rays[..., 1]), 0.0)
    return torch.tensor(value, dtype=torch.float32).expand(3, h, w), K, poses


def crossing_points(
    x: torch.Tensor, half_width: torch.Tensor, cfg: ModelConfig, ends: torch.Tensor | None = None
) -> torch.Tensor:
    """`(len(x), 3, P, 3)` crossings from ego y `ends[:, 0]` to `ends[:, 1]` (default −3 to +3 m) at ego x `x`
    (centerline direction +y, so left is at −x), `half_width` either side along x, on the ground."""
    if ends is None:
        ends = torch.tensor([-3.0, 3.0]).expand(len(x), 2)
    t = torch.linspace(0, 1, cfg.num_points)
    y = ends[:, :1] * (1 - t) + ends[:, 1:] * t  # (len(x), P)
    center = torch.stack([x[:, None].expand_as(y), y, torch.zeros_like(y)], -1)
    o = torch.stack([-half_width, torch.zeros_like(x), torch.zeros_like(x)], -1)[:, None]
    return torch.stack([center, center + o, center - o], 1)


def test_edge_refiner_reads_the_pixels_across_each_boundary() -> None:
    cfg = replace(TINY, edge_refine_points=4)
    with pytest.raises(ValueError, match="edge_refine_points"):
        replace(cfg, images=False).validate()
    image, K, poses = ground_image(cfg, lambda x, y: x)  # every pixel holds its ground point's x
    refiner = EdgeRefiner(cfg)
    points = crossing_points(torch.tensor([10.0]), torch.tensor([1.5]), cfg)[None]  # left edge at x 8.5, right 11.5
    # A second camera, absent, with another image: never read, but counted as present cameras are.
    images = torch.stack([image, torch.full_like(image, 100.0)])[None]
    mask = torch.tensor([[True, False]])
    features, normal = refiner.profiles(points, images, K.expand(1, 2, 3, 3), poses.expand(1, 2, 4, 4), mask)
    assert features.shape == (1, 1, 2, 4, EDGE_SAMPLES, 4)
    assert torch.allclose(normal, torch.tensor([-1.0, 0.0, 0.0]).expand_as(normal))
    steps = torch.linspace(-EDGE_RANGE_M, EDGE_RANGE_M, EDGE_SAMPLES)
    # From inside to outside: the left profile runs towards −x from 8.5, the right one towards +x from 11.5.
    assert torch.allclose(features[0, 0, 0, :, :, 0], (8.5 - steps).expand(4, -1), atol=0.1)
    assert torch.allclose(features[0, 0, 1, :, :, 0], (11.5 + steps).expand(4, -1), atol=0.1)
    assert torch.equal(features[..., 3], torch.full_like(features[..., 3], 0.5))  # one of the two cameras
    # At initialisation the shift is zero: the refined geometry is the decoder's.
    output = {"points": points, "logits": torch.zeros(1, 1, cfg.num_classes)}
    refined = refiner(output, images, K.expand(1, 2, 3, 3), poses.expand(1, 2, 4, 4), mask)
    assert torch.equal(refined["points"], points) and refined["coarse_points"] is points


def test_on_ground_takes_the_heights_from_the_present_prior_boundaries() -> None:
    cfg = TINY

    def road(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return -1.6 + 0.02 * x - 0.01 * y  # a gently tilted road under the ego

    # Three prior lanes along x (0–30 m) at y −4, 0, 4 on the road, and an absent element at +5 m where the query is.
    lanes = crossing_points(
        torch.tensor([-4.0, 0.0, 4.0]), torch.full((3,), 1.75), cfg, torch.tensor([[0.0, 30.0]] * 3)
    )
    lanes = lanes[..., [1, 0, 2]]  # crossing_points runs across x: swap to run along it
    lanes[..., 2] = road(lanes[..., 0], lanes[..., 1])
    ghost = crossing_points(torch.tensor([11.0]), torch.tensor([1.5]), cfg)
    ghost[..., 2] = 5.0
    prior = torch.cat([lanes, ghost])[None]
    mask = torch.tensor([[True, True, True, False]])
    points = crossing_points(torch.tensor([11.0, 55.0]), torch.tensor([1.5, 1.5]), cfg)[None]  # one far from all
    points[..., 2] = 0.7  # the decoder's heights, wrong
    grounded = on_ground(points, prior, mask)
    assert torch.equal(grounded[..., :2], points[..., :2])
    near = grounded[0, 0]
    assert torch.allclose(near[..., 2], road(near[..., 0], near[..., 1]), atol=0.05)
    assert torch.equal(grounded[0, 1], points[0, 1])  # no prior boundary within GROUND_RADIUS_M: its own height
    assert torch.equal(on_ground(points, prior[:, :0], mask[:, :0]), points)  # an empty prior changes nothing


def test_edge_refiner_reads_the_road_whatever_height_the_decoder_gives() -> None:
    """With the prior map on flat ground (z 0), a crossing given 0.3 m above it is read and refined on the road."""
    cfg = replace(TINY, edge_refine_points=4)
    image, K, poses = ground_image(cfg, lambda x, y: x)  # every pixel holds its ground point's x
    refiner = EdgeRefiner(cfg)
    seen: list[torch.Tensor] = []
    refiner.evidence.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    points = crossing_points(torch.tensor([10.0]), torch.tensor([1.5]), cfg)[None]  # left edge at x 8.5
    lifted = points + torch.tensor([0.0, 0.0, 0.3])
    lanes = crossing_points(torch.tensor([-3.0, 3.0]), torch.full((2,), 1.75), cfg, torch.tensor([[0.0, 30.0]] * 2))
    prior = lanes[..., [1, 0, 2]][None]  # two lanes along x on the ground
    cameras = (image[None, None], K, poses, torch.ones(1, 1, dtype=torch.bool))
    output = {"points": lifted, "logits": torch.zeros(1, 1, cfg.num_classes)}
    steps = torch.linspace(-EDGE_RANGE_M, EDGE_RANGE_M, EDGE_SAMPLES)
    for prior_points, left_x_read in ((prior, 8.5 - steps), (None, None)):
        seen.clear()
        mask = None if prior_points is None else torch.ones(1, 2, dtype=torch.bool)
        refined = refiner(output, *cameras, prior_points, mask)["points"]
        read = seen[0][: cfg.edge_refine_points, 0]  # (R, S): the left side's profiles, channel 0 (ground x)
        if left_x_read is None:  # above the road, the rays meet the ground farther: the profiles read beyond
            assert (read > 8.5 - steps + 0.5).all() and torch.allclose(refined, lifted, atol=1e-6)
        else:
            assert torch.allclose(read, left_x_read.expand_as(read), atol=0.1)
            assert torch.allclose(refined, points, atol=1e-6)  # on the ground, unmoved at initialisation


def test_edge_refiner_passes_each_read_at_the_last_ones_geometry() -> None:
    cfg = replace(TINY, edge_refine_points=4, edge_refine_passes=2)
    for bad in (replace(cfg, edge_refine_passes=0), replace(cfg, edge_refine_points=0)):
        with pytest.raises(ValueError, match="edge_refine_passes"):
            bad.validate()
    assert cfg.without_images().edge_refine_passes == 1
    # The passes are chosen at prediction on the same weights; a config that builds other parameters is refused.
    model = build_model(cfg)
    again = reconfigured(model, replace(cfg, edge_refine_passes=3))
    assert again.refiner.config.edge_refine_passes == 3 and again.config.edge_refine_passes == 3
    weights, kept = model.state_dict(), again.state_dict()
    assert weights.keys() == kept.keys() and all(torch.equal(weights[k], kept[k]) for k in weights)
    with pytest.raises(RuntimeError, match="end_evidence"):
        reconfigured(model, replace(cfg, edge_refine_ends=True))
    image, K, poses = ground_image(cfg, lambda x, y: x)
    cameras = (image[None, None], K, poses, torch.ones(1, 1, dtype=torch.bool))
    points = crossing_points(torch.tensor([16.0]), torch.tensor([1.5]), cfg)[None]  # edges at x 14.5 and 17.5
    output = {"points": points, "logits": torch.zeros(1, 1, cfg.num_classes)}
    outward = torch.linspace(-30.0, 30.0, EDGE_SAMPLES)  # scores peaked at the outer sample: +EDGE_RANGE_M a pass
    for passes in (1, 2, 3):
        refiner = EdgeRefiner(replace(cfg, edge_refine_passes=passes))
        read: list[torch.Tensor] = []
        refiner.evidence.register_forward_hook(lambda m, i, o, read=read: read.append(i[0]) or o + outward)
        refined = refiner(output, *cameras)["points"][0, 0, 1:, :, 0]  # (2, P): the boundaries' x
        assert len(read) == passes
        left = 14.5 - passes * EDGE_RANGE_M
        assert torch.allclose(refined, torch.tensor([left, 17.5 + passes * EDGE_RANGE_M])[:, None], atol=1e-3)
        # The last pass read its left profiles from the last but one's left boundary outward.
        steps = torch.linspace(-EDGE_RANGE_M, EDGE_RANGE_M, EDGE_SAMPLES)
        last_left = read[-1][: cfg.edge_refine_points, 0]  # (R, S): channel 0, the ground x
        assert torch.allclose(last_left, (left + EDGE_RANGE_M - steps).expand_as(last_left), atol=0.1)


Frames = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def painted_frames(
    cfg: ModelConfig, paint: list[Callable[..., np.ndarray]], g: torch.Generator
) -> tuple[torch.Tensor, ...]:
    """`(images, K, poses)` of `len(paint)` frames `(n, 1, ...)`, each one camera over flat ground painted 1 where
    `paint[i](x, y)` holds and −1 elsewhere, with noise."""
    images, K, poses = [], None, None
    for inside in paint:
        image, K, poses = ground_image(cfg, lambda x, y, inside=inside: np.where(inside(x, y), 1.0, -1.0))
        images.append(image + 0.2 * torch.randn(image.shape, generator=g))
    n = len(paint)
    return torch.stack(images)[:, None], K.expand(n, 1, 3, 3), poses.expand(n, 1, 4, 4)


def trained_alone(
    cfg: ModelConfig, batch: Callable[[int], Frames], logits: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """An `EdgeRefiner` trained alone for 150 steps of 8 frames on the geometry L1 (`logits` `(C,)` every query's),
    then `(coarse, truth, refined)` on 32 new frames."""
    torch.manual_seed(0)
    refiner = EdgeRefiner(cfg)
    optimizer = torch.optim.Adam(refiner.parameters(), lr=3e-3)
    for _ in range(150):
        coarse, truth, images, K, poses = batch(8)
        output = {"points": coarse, "logits": logits.expand(8, 1, -1)}
        refined = refiner(output, images, K, poses, torch.ones(8, 1, dtype=torch.bool))["points"]
        loss = (refined - truth).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    coarse, truth, images, K, poses = batch(32)
    with torch.no_grad():
        output = {"points": coarse, "logits": logits.expand(32, 1, -1)}
        refined = refiner(output, images, K, poses, torch.ones(32, 1, dtype=torch.bool))["points"]
    return coarse, truth, refined


def test_edge_refiner_learns_to_move_the_boundaries_onto_the_paint() -> None:
    """A painted band on the road (2–4 m wide, 8–14 m ahead) and crossings whose edges are up to 1 m off: trained on
    the geometry loss alone, the refiner puts the edges within a fraction of that."""
    cfg = replace(TINY, edge_refine_points=4)
    g = torch.Generator().manual_seed(0)

    def batch(n: int) -> Frames:
        x0, half = 8 + 6 * torch.rand(n, generator=g), 1 + torch.rand(n, generator=g)
        paint = [
            lambda x, y, a=a, b=b: (x > a) & (x < b)
            for a, b in zip((x0 - half).tolist(), (x0 + half).tolist(), strict=True)
        ]
        images, K, poses = painted_frames(cfg, paint, g)
        truth = crossing_points(x0, half, cfg)
        err = 2 * torch.rand(n, 2, generator=g) - 1  # metres along x, each edge
        coarse = crossing_points(x0 + (err[:, 1] - err[:, 0]) / 2, half - (err[:, 0] + err[:, 1]) / 2, cfg)
        return coarse[:, None], truth[:, None], images, K, poses  # one query per frame

    coarse, truth, refined = trained_alone(cfg, batch, torch.zeros(cfg.num_classes))
    before, after = [float((p[:, :, 1:] - truth[:, :, 1:]).abs()[..., 0].mean()) for p in (coarse, refined)]
    assert before > 0.4 and after < 0.5 * before, (before, after)
    assert torch.allclose(refined[:, :, 0], (refined[:, :, 1] + refined[:, :, 2]) / 2)


def test_edge_refiner_reads_and_moves_the_crossings_ends_only() -> None:
    cfg = replace(TINY, edge_refine_points=4, edge_refine_ends=True)
    with pytest.raises(ValueError, match="edge_refine_ends"):
        replace(cfg, edge_refine_points=0).validate()
    assert not cfg.without_images().edge_refine_ends
    image, K, poses = ground_image(cfg, lambda x, y: y)  # every pixel holds its ground point's y
    refiner = EdgeRefiner(cfg)
    points = crossing_points(torch.tensor([16.0]), torch.tensor([1.5]), cfg)[None]  # ends at y −3 and +3
    cameras = (image[None, None], K, poses, torch.ones(1, 1, dtype=torch.bool))
    features, along = refiner.end_profiles(points, *cameras)
    assert torch.equal(features[..., 3], torch.ones_like(features[..., 3]))  # the camera sees every sample
    assert features.shape == (1, 1, 2, 4, END_SAMPLES, 4)
    assert torch.allclose(along, torch.tensor([0.0, 1.0, 0.0]).expand_as(along))
    steps = torch.linspace(-END_RANGE_M, END_RANGE_M, END_SAMPLES)
    # From inside to outside: the first end's profile runs towards −y from −3, the last one's towards +y from +3.
    assert torch.allclose(features[0, 0, 0, :, :, 0], (-3 - steps).expand(4, -1), atol=0.1)
    assert torch.allclose(features[0, 0, 1, :, :, 0], (3 + steps).expand(4, -1), atol=0.1)
    # Scores peaked at the outer sample: a crossing's ends move out by the range, a lane's stay, and both keep their
    # boundaries (the boundary head is still at zero shift) and their width.
    refiner.end_evidence.register_forward_hook(lambda m, i, o: o + torch.linspace(-30.0, 30.0, END_SAMPLES))
    both = torch.cat([points, points], 1)
    logits = torch.tensor([[[-20.0, 20.0], [20.0, -20.0]]])  # query 0 a crossing, query 1 a lane
    cameras = (image.expand(1, 1, 3, *cfg.image_size), K, poses, torch.ones(1, 1, dtype=torch.bool))
    refined = refiner({"points": both, "logits": logits}, *cameras)["points"]
    y = refined[0, :, :, :, 1]  # (Q, 3, P)
    assert torch.allclose(y[0, :, 0], torch.full((3,), -3 - END_RANGE_M), atol=1e-3)
    assert torch.allclose(y[0, :, -1], torch.full((3,), 3 + END_RANGE_M), atol=1e-3)
    assert torch.allclose(refined[0, 1], points[0, 0], atol=1e-4)
    assert torch.allclose(refined[0, :, :, :, 0], both[0, :, :, :, 0])  # along the road: unmoved
    # Denoising moves the ends of the queries scored as crossings only, by at most the noise's share of the range.
    noisy = EdgeRefiner(replace(cfg, edge_refine_noise_m=1.0)).train()
    moved = (
        noisy({"points": both, "logits": logits}, *cameras)["denoised_points"][0, :, :, [0, -1], 1]
        - both[0, :, :, [0, -1], 1]
    )  # (Q, 3, 2): the ends' shift along y
    assert (moved[0].abs() > 0).all() and (moved[0].abs() <= END_RANGE_M / EDGE_RANGE_M + 1e-4).all()
    assert torch.equal(moved[1], torch.zeros_like(moved[1]))


def test_edge_refiner_learns_to_move_the_crossings_ends_onto_the_paint() -> None:
    """A painted crossing (1.5 m either side of 10–13 m ahead, its ends 1 m either side of ±2 m) and crossings whose
    ends are up to 1 m off: trained on the geometry loss alone, the refiner puts the ends within a fraction of that."""
    cfg = replace(TINY, edge_refine_points=4, edge_refine_ends=True)
    g = torch.Generator().manual_seed(0)

    def batch(n: int) -> Frames:
        x0, half = 10 + 3 * torch.rand(n, generator=g), torch.full((n,), 1.5)
        ends = torch.stack([-2 - torch.rand(n, generator=g), 2 + torch.rand(n, generator=g)], 1)
        paint = [
            lambda x, y, xa=xa, xb=xb, ya=ya, yb=yb: (x > xa) & (x < xb) & (y > ya) & (y < yb)
            for xa, xb, ya, yb in zip((x0 - half).tolist(), (x0 + half).tolist(), *ends.T.tolist(), strict=True)
        ]
        images, K, poses = painted_frames(cfg, paint, g)
        truth = crossing_points(x0, half, cfg, ends)
        coarse = crossing_points(x0, half, cfg, ends + 2 * torch.rand(n, 2, generator=g) - 1)
        return coarse[:, None], truth[:, None], images, K, poses

    coarse, truth, refined = trained_alone(cfg, batch, torch.tensor([-20.0, 20.0]))  # every query a crossing
    before, after = [float((p[..., [0, -1], 1] - truth[..., [0, -1], 1]).abs().mean()) for p in (coarse, refined)]
    assert before > 0.3 and after < 0.5 * before, (before, after)


def test_edge_refiner_turns_each_boundary_by_its_halves_shifts() -> None:
    cfg = replace(TINY, edge_refine_points=4, edge_refine_turn=True)
    with pytest.raises(ValueError, match="edge_refine_turn"):
        replace(cfg, edge_refine_points=1).validate()
    assert not cfg.without_images().edge_refine_turn
    image, K, poses = ground_image(cfg, lambda x, y: x)
    cameras = (image[None, None], K, poses, torch.ones(1, 1, dtype=torch.bool))
    points = crossing_points(torch.tensor([16.0]), torch.tensor([1.5]), cfg)[None]  # edges at x 14.5 and 17.5
    output = {"points": points, "logits": torch.zeros(1, 1, cfg.num_classes)}
    refiner = EdgeRefiner(cfg)
    assert torch.equal(refiner(output, *cameras)["points"], points)  # zero shift and slope at initialisation
    # Scores peaked outward on each boundary's first two profiles and inward on its last two: the halves shift by
    # +EDGE_RANGE_M and −EDGE_RANGE_M, the whole by 0 (the sums cancel), so each boundary turns about its middle,
    # by the halves' difference over the distance between their centres (2 / 3 of the boundary with 4 profiles).
    ramp = torch.linspace(-30.0, 30.0, EDGE_SAMPLES)
    sign = torch.tensor([1.0, 1.0, -1.0, -1.0]).repeat(2)[:, None, None]  # (2 sides · 4 points, 1, 1), left first
    refiner.evidence.register_forward_hook(lambda m, i, o: o + sign * ramp)
    refined = refiner(output, *cameras)["points"][0, 0]  # (3, P, 3)
    t = torch.linspace(-0.5, 0.5, cfg.num_points)
    shift = -2 * EDGE_RANGE_M / (2 / 3) * t  # outward, along each boundary
    assert torch.allclose(refined[1, :, 0], 14.5 - shift, atol=1e-2)  # the left boundary's outward is −x
    assert torch.allclose(refined[2, :, 0], 17.5 + shift, atol=1e-2)
    assert torch.allclose(refined[0], (refined[1] + refined[2]) / 2)
    assert torch.equal(refined[..., 1], points[0, 0, ..., 1])  # across the road: unmoved


def test_edge_refiner_learns_to_turn_the_boundaries_onto_the_paint() -> None:
    """A painted band on the road whose edges lie up to 17° off the crossings' (placed at the band's middle):
    trained on the geometry loss alone, the turning refiner puts the boundaries' ends within a fraction of that."""
    cfg = replace(TINY, edge_refine_points=4, edge_refine_turn=True)
    g = torch.Generator().manual_seed(0)

    def batch(n: int) -> Frames:
        x0, slope = 10 + 4 * torch.rand(n, generator=g), 0.6 * torch.rand(n, generator=g) - 0.3
        paint = [
            lambda x, y, a=a, k=k: np.abs(x - a - k * y) < 1.5 for a, k in zip(x0.tolist(), slope.tolist(), strict=True)
        ]
        images, K, poses = painted_frames(cfg, paint, g)
        coarse = crossing_points(x0, torch.full((n,), 1.5), cfg)
        truth = coarse.clone()
        truth[..., 0] += slope[:, None, None] * truth[..., 1]  # each point along x by the band's slope at its y
        return coarse[:, None], truth[:, None], images, K, poses

    coarse, truth, refined = trained_alone(cfg, batch, torch.zeros(cfg.num_classes))
    before, after = [float((p[:, :, 1:] - truth[:, :, 1:]).abs()[..., [0, -1], 0].mean()) for p in (coarse, refined)]
    assert before > 0.3 and after < 0.5 * before, (before, after)


def test_edge_refiner_leaves_the_prior_elements_and_trains_the_decoder_apart() -> None:
    cfg = replace(TINY, prior_mode="queries", num_queries=40, selected_queries=10, edge_refine_points=4)
    torch.manual_seed(0)
    model = build_model(cfg)
    ramp = torch.linspace(-10.0, 10.0, EDGE_SAMPLES)
    model.refiner.evidence.register_forward_hook(lambda m, i, o: o + ramp)  # scores peaked outside: a shift everywhere
    batch = inputs(cfg)
    batch.prior_mask[1] = False  # frame 1: no prior element, so its targets are matched to the refined queries
    outputs = model(batch)
    last = outputs[-1]
    moved = (last["points"] - last["coarse_points"]).abs().flatten(2).amax(-1)  # (B, Q)
    assert torch.equal(moved[:, : cfg.max_prior_elements], torch.zeros_like(moved[:, : cfg.max_prior_elements]))
    assert (moved[:, cfg.max_prior_elements :] > 0.1).all()
    terms = layer_losses(last, targets(), cfg)
    assert {"reg", "coarse"} <= set(terms) and terms["reg"] != terms["coarse"]  # matched on the refined geometry
    # The refined geometry's loss reaches the refiner only; the decoder learns from the unrefined geometry.
    refined_only = layer_losses({k: v for k, v in last.items() if k != "coarse_points"}, targets(), cfg)["reg"]
    refined_only.backward()
    assert model.refiner.evidence[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.decoder.parameters())
    # Denoising: in training every query, the prior's too, is refined from its geometry moved by the noise.
    noisy = build_model(replace(cfg, edge_refine_noise_m=1.0))
    assert "denoised_points" not in noisy.eval()(batch)[-1]
    last = noisy.train()(batch)[-1]
    # The boundaries are set on the prior's ground first (frame 1 has none: its heights stay), then moved in the
    # ground plane; the centerline lies between them.
    ground = on_ground(last["coarse_points"].detach(), batch.prior_points, batch.prior_mask)[:, :, 1:, :, 2]
    assert torch.allclose(last["denoised_points"][:, :, 1:, :, 2], ground)
    assert torch.equal(ground[1], last["coarse_points"][1, :, 1:, :, 2]) and not torch.allclose(
        ground[0], last["coarse_points"][0, :, 1:, :, 2]
    )
    moved = (last["denoised_points"] - last["coarse_points"])[..., :2].abs().flatten(2).amax(-1)
    assert (moved > 0).all() and (moved < 2 * 1.0 + 1e-4).all()  # the refiner starts at zero shift
    # So each boundary is the unrefined one moved rigidly along its normal, by at most the noise.
    length = (last["denoised_points"] - last["coarse_points"])[:, :, 1:, :, :2].norm(dim=-1)  # (B, Q, 2, P)
    assert torch.allclose(length, length[..., :1].expand_as(length), atol=1e-4) and (length <= 1.0 + 1e-4).all()
    terms = layer_losses(last, targets(), replace(cfg, edge_refine_noise_m=1.0))
    assert terms["denoise"] != terms["reg"]  # learnt on the noised geometry
    terms["denoise"].backward()
    assert noisy.refiner.evidence[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in noisy.decoder.parameters())


def test_the_no_image_control_is_the_image_network_without_its_camera_branch() -> None:
    cfg = replace(TINY, w_perspective=1.0, decoder_image_points=2, edge_refine_points=4)
    control = cfg.without_images()
    control.validate()
    assert (control.images, control.w_perspective, control.decoder_image_points, control.edge_refine_points) == (
        False,
        0.0,
        0,
        0,
    )
    assert control == replace(TINY, images=False)
    torch.manual_seed(0)
    ours = build_model(control).state_dict()
    torch.manual_seed(0)
    plain = build_model(replace(TINY, images=False)).state_dict()
    assert ours.keys() == plain.keys() and all(torch.equal(ours[k], plain[k]) for k in ours)
