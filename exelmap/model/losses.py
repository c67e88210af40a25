"""Hungarian matching and the training losses (LaneSegNet's weights, plus ExelMap's change heads).

Matching, per sample: cost = `match_cls` · focal class cost + `match_reg` · L1 on the 90 geometry values
(centerline, left, right; metres), solved by `scipy.optimize.linear_sum_assignment` on a detached cost with NaN and
infinities replaced (the solver raises on them).

Losses, for every decoder layer (auxiliary outputs) and summed:

- class: sigmoid focal loss (α 0.25, γ 2) over all queries and classes, summed and divided by max(1, matched);
- geometry: L1 over the 90 values of matched queries / max(1, matched); with `edge_refine_points` the last
  layer's refined geometry (`points`, whose loss reaches only the edge refiner) and, as `coarse`, its unrefined
  `coarse_points` (which trains the decoder), both matched on the refined geometry; with `edge_refine_noise_m`,
  as `denoise`, the refiner's output from the unrefined geometry with noise (`denoised_points`), on the same matches;
- boundary types: cross-entropy of left and right types of matched queries (each weighted `w_type`);
- topology: sigmoid focal loss on the successor logits between matched queries, averaged over those pairs;
- instance masks (models with `w_mask`): per matched query of an element that is not deleted (the cameras see
  it), binary cross-entropy of its BEV mask logits against `Target.coverage`, averaged over the cells, plus
  the dice loss 1 − (2 Σ p·t + 1) / (Σ p + Σ t + 1), each weighed `w_mask`, / max(1, matched), as LaneSegNet;
- BEV cells (models with `selected_queries`, once, not per layer): sigmoid focal loss of the cell class logits
  against `Target.cells`, summed and divided by max(1, covered cells);
- perspective supervision (models with `w_perspective`, once): per present camera and class, binary
  cross-entropy of the pixel logits against `Target.perspective` averaged over the pixels to learn from, plus the
  dice loss over them, averaged over cameras and classes, weighed `w_perspective`;
- each detected change (insertion, deletion, marking): binary cross-entropy over all queries (matched ones take
  the target's `change` label, unmatched ones "no change"), summed and divided by max(1, matched); a changed
  query's term weighs `ModelConfig.pos_weight(change)`. The evaluation flags a change where its probability
  reaches 0.5: with weight 1 the heads are calibrated (p = how likely the query is a changed element), and a
  weight w > 1 moves the flag to a calibrated probability of 1 / (1 + w), for the balanced accuracies the paper
  reports. (A focal loss, as for the classes, holds every probability near its α-weighted equilibrium, about
  0.3, below 0.5.) `ModelConfig.flag_threshold` moves the flag at inference (the loss does not see it): the model
  writes each head's odds over those of its threshold (`exelmap.model.network.outputs_to_elements`).
- queries that are padding (`valid` false in the outputs) are never matched (`match`);
- the one-to-many group (models with `aux_repeat`, the outputs' `aux_*` keys, every layer): class, geometry and
  type losses as above against the targets each repeated `aux_repeat` times, weighted `w_aux`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from exelmap.data.change import DETECTED, Change
from exelmap.model.config import ModelConfig


@dataclass
class Target:
    """Ground truth of one sample.

    Args:
        points: `(T, 3, P, 3)` centerline, left, right; ego frame, metres.
        kind: `(T,)` long class (0 lane, 1 ped_crossing).
        types: `(T, 2)` long left / right boundary types.
        change: `(T,)` long `Change` labels.
        topology: `(T, T)` float successor adjacency (`[i, j] = 1`: j succeeds i), or None.
        cells: `(num_classes, bev_h · bev_w)` 0/1 BEV cells covered by the current map's elements (the deleted
            ones are not painted), for models with `selected_queries`; else None.
        cell_elements: `(num_classes, bev_h · bev_w)` long: the index into `points` of the current map's element
            that covers each cell (`exelmap.model.geometry.bev_cell_elements`), -1 where none; with `cells`.
        coverage: `(T, bev_h · bev_w)` float: the share of each BEV cell each element covers
            (`exelmap.model.geometry.bev_cell_coverage`), for models with `w_mask`; else None.
        perspective: `(N, num_classes, h, w)` float 0/1: what each camera shows of the current map, and
        perspective_valid: `(N, h, w)` bool, the pixels to learn from (`exelmap.model.geometry.perspective_targets`),
            for models with `w_perspective`; else None.
    """

    points: Tensor
    kind: Tensor
    types: Tensor
    change: Tensor
    topology: Tensor | None = None
    cells: Tensor | None = None
    cell_elements: Tensor | None = None
    coverage: Tensor | None = None
    perspective: Tensor | None = None
    perspective_valid: Tensor | None = None


def sigmoid_focal(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Element-wise sigmoid focal loss (not reduced)."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    return loss * (alpha * targets + (1 - alpha) * (1 - targets))


def match(
    logits: Tensor, points: Tensor, target: Target, config: ModelConfig, valid: Tensor | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of one sample's queries to its targets: `(query indices, target indices)`.

    Queries not `valid` `(Q,)` (padding slots, whose class logits are -10⁴) are never matched: a target matched to
    one would put a focal loss of thousands on a logit that cannot move. Targets beyond the valid queries stay
    unmatched.
    """
    if len(target.kind) == 0 or (valid is not None and not bool(valid.any())):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    with torch.no_grad():
        p = logits.float().sigmoid()[:, target.kind]  # (Q, T)
        a, g = config.focal_alpha, config.focal_gamma
        pos = a * (1 - p) ** g * -(p + 1e-8).log()
        neg = (1 - a) * p**g * -(1 - p + 1e-8).log()
        reg = torch.cdist(points.float().flatten(1), target.points.float().flatten(1), p=1)
        cost = config.match_cls * (pos - neg) + config.match_reg * reg
        cost = torch.nan_to_num(cost, nan=1e6, posinf=1e6, neginf=-1e6).clamp(-1e6, 1e6)
        if valid is not None:
            index = torch.nonzero(valid)[:, 0]
            cost = cost[index]
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    if valid is not None:
        rows = index.cpu().numpy()[rows]
    return rows.astype(np.int64), cols.astype(np.int64)


def layer_losses(
    out: dict[str, Tensor], targets: list[Target], config: ModelConfig, detection_only: bool = False
) -> dict[str, Tensor]:
    """Losses of one decoder layer's outputs over the batch (see module docstring); with `detection_only` (the
    one-to-many group) the class, geometry and type terms alone."""
    cfg = config
    b, q, c = out["logits"].shape
    device = out["logits"].device
    cls_target = torch.zeros(b, q, c, device=device)
    change_target = torch.zeros(b, q, len(DETECTED), device=device)
    detected = torch.as_tensor([int(c) for c in DETECTED], device=device)
    reg, coarse, denoised, types, topo, masks = [], [], [], [], [], []
    num_matched = 0
    for i, t in enumerate(targets):
        rows, cols = match(out["logits"][i], out["points"][i], t, cfg, out["valid"][i] if "valid" in out else None)
        if len(rows) == 0:
            continue
        r, k = torch.as_tensor(rows, device=device), torch.as_tensor(cols, device=device)
        num_matched += len(rows)
        cls_target[i, r, t.kind[k]] = 1
        change_target[i, r] = (t.change[k, None] == detected).float()
        reg.append((out["points"][i, r] - t.points[k]).abs().sum())
        if "coarse_points" in out:
            coarse.append((out["coarse_points"][i, r] - t.points[k]).abs().sum())
        if "denoised_points" in out:
            denoised.append((out["denoised_points"][i, r] - t.points[k]).abs().sum())
        types.append(
            F.cross_entropy(
                out["types"][i, r].reshape(-1, cfg.num_boundary_types), t.types[k].reshape(-1), reduction="sum"
            )
        )
        if "masks" in out:
            if t.coverage is None:
                raise ValueError("targets lack mask coverage: build samples with the model config that has w_mask")
            seen = t.change[k] != int(Change.DELETED)
            masks.append(_mask_loss(out["masks"][i, r[seen]], t.coverage[k[seen]].to(out["masks"])))
        if not detection_only and t.topology is not None and len(rows) > 1:
            pred = out["topology"][i][r][:, r]
            topo.append(sigmoid_focal(pred, t.topology[k][:, k].float(), cfg.focal_alpha, cfg.focal_gamma).mean())
    norm = max(1, num_matched)
    zero = out["logits"].sum() * 0
    terms = {
        "cls": cfg.w_cls * sigmoid_focal(out["logits"], cls_target, cfg.focal_alpha, cfg.focal_gamma).sum() / norm,
        "reg": cfg.w_reg * (torch.stack(reg).sum() if reg else zero) / norm,
        "types": cfg.w_type * (torch.stack(types).sum() if types else zero) / norm,
    }
    for name, key, values in (("coarse", "coarse_points", coarse), ("denoise", "denoised_points", denoised)):
        if key in out:
            unmatched = zero + out[key].sum() * 0
            terms[name] = cfg.w_reg * (torch.stack(values).sum() if values else unmatched) / norm
    if masks:
        terms["mask"] = cfg.w_mask * torch.stack(masks).sum() / norm
    elif "masks" in out:
        terms["mask"] = zero + out["masks"].sum() * 0
    if detection_only:
        return terms
    return terms | {
        "topology": cfg.w_topo * (torch.stack(topo).mean() if topo else zero + out["topology"].sum() * 0),
        **{
            c.noun: cfg.w_change * _change_bce(out["change"][..., k], change_target[..., k], cfg.pos_weight(c)) / norm
            for k, c in enumerate(DETECTED)
        },
    }


def _mask_loss(logits: Tensor, coverage: Tensor) -> Tensor:
    """Summed over `(M, HW)` masks: cross-entropy averaged over the cells, plus dice (module docstring)."""
    bce = F.binary_cross_entropy_with_logits(logits, coverage, reduction="none").mean(1)
    p = logits.sigmoid()
    dice = 1 - (2 * (p * coverage).sum(1) + 1) / (p.sum(1) + coverage.sum(1) + 1)
    return (bce + dice).sum()


def _change_bce(logits: Tensor, target: Tensor, pos_weight: float) -> Tensor:
    weight = logits.new_tensor(pos_weight)
    return F.binary_cross_entropy_with_logits(logits, target, pos_weight=weight, reduction="sum")


def total_loss(
    outputs: list[dict[str, Tensor]], targets: list[Target], config: ModelConfig
) -> tuple[Tensor, dict[str, float]]:
    """Sum of all layers' losses, and the last layer's terms (floats) for logging."""
    per_layer = [layer_losses(out, targets, config) for out in outputs]
    total = sum(sum(terms.values()) for terms in per_layer)
    logged = {k: float(v.detach()) for k, v in per_layer[-1].items()}
    if "cells" in outputs[0]:
        bev = bev_loss(outputs[0]["cells"], targets, config)
        total = total + bev
        logged["bev"] = float(bev.detach())
    if "cell_points" in outputs[0]:
        cell_reg = cell_geometry_loss(outputs[0]["cell_points"], targets, config)
        total = total + cell_reg
        logged["cell_reg"] = float(cell_reg.detach())
    if "perspective" in outputs[0]:
        perspective = perspective_loss(outputs[0]["perspective"], targets, config)
        total = total + perspective
        logged["perspective"] = float(perspective.detach())
    if "aux_logits" in outputs[0]:
        repeated = [_repeated(t, config.aux_repeat) for t in targets]
        aux = [
            layer_losses({k[4:]: v for k, v in out.items() if k.startswith("aux_")}, repeated, config, True)
            for out in outputs
        ]
        aux_total = config.w_aux * sum(sum(terms.values()) for terms in aux)
        total = total + aux_total
        logged["aux"] = float(aux_total.detach()) / len(aux)
    return total, logged


def _repeated(target: Target, times: int) -> Target:
    """`target`'s elements each `times` times over (the one-to-many group's targets; no topology or cells)."""
    return Target(
        target.points.repeat(times, 1, 1, 1),
        target.kind.repeat(times),
        target.types.repeat(times, 1),
        target.change.repeat(times),
    )


def bev_loss(cells: Tensor, targets: list[Target], config: ModelConfig) -> Tensor:
    """Focal loss of the `(B, bev_h · bev_w, C)` cell logits against the targets' covered cells."""
    if any(t.cells is None for t in targets):
        raise ValueError("targets lack BEV cells: build samples with the model config that has selected_queries")
    truth = torch.stack([t.cells for t in targets]).transpose(1, 2).to(cells)
    focal = sigmoid_focal(cells, truth, config.focal_alpha, config.focal_gamma).sum()
    return config.w_bev * focal / truth.sum().clamp(min=1)


def cell_geometry_loss(points: Tensor, targets: list[Target], config: ModelConfig) -> Tensor:
    """L1 of the `(B, bev_h · bev_w, C, 3, P, 3)` elements regressed at each cell for each class against the
    current map's element covering the cell (`Target.cell_elements`), weighed as the decoder's geometry
    (`w_reg` per coordinate) and averaged over the covered (cell, class) pairs."""
    if any(t.cell_elements is None for t in targets):
        raise ValueError("targets lack BEV cells: build samples with the model config that has selected_queries")
    total, count = points.sum() * 0, 0
    for i, t in enumerate(targets):
        k, cell = torch.nonzero(t.cell_elements >= 0, as_tuple=True)
        total = total + (points[i, cell, k] - t.points[t.cell_elements[k, cell]].to(points)).abs().sum()
        count += len(k)
    return config.w_reg * total / max(1, count)


def perspective_loss(logits: Tensor, targets: list[Target], config: ModelConfig) -> Tensor:
    """Cross-entropy plus dice of the `(B, N, C, h, w)` perspective logits against each sample's cameras' masks
    (module docstring); logits of another grid size are resized to the targets' first."""
    if any(t.perspective is None or t.perspective_valid is None for t in targets):
        raise ValueError("targets lack perspective masks: build samples with the model config that has w_perspective")
    total, count = logits[:, :0].sum(), 0  # zero, in the graph; padded cameras are never read
    for i, t in enumerate(targets):
        truth, valid = t.perspective.to(logits), t.perspective_valid.to(logits.device)
        pred = logits[i, : len(truth)]
        if pred.shape[-2:] != truth.shape[-2:]:
            pred = F.interpolate(pred, size=truth.shape[-2:], mode="bilinear", align_corners=False)
        weight = valid[:, None].float().expand_as(truth)
        pixels = weight.sum((2, 3)).clamp(min=1)
        bce = (F.binary_cross_entropy_with_logits(pred, truth, reduction="none") * weight).sum((2, 3)) / pixels
        p = pred.sigmoid() * weight
        dice = 1 - (2 * (p * truth).sum((2, 3)) + 1) / (p.sum((2, 3)) + (truth * weight).sum((2, 3)) + 1)
        total = total + (bce + dice).sum()
        count += bce.numel()
    return config.w_perspective * total / max(1, count)
