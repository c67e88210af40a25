"""`ModelConfig`: every constant of the ExelMap network, with presets `paper` and `tiny`.

`paper` follows LaneSegNet (ResNet-50 + FPN 256 × 4 levels, 3 BEV encoder and 6 decoder layers, 200 queries,
8 heads, lane attention with 32 points, instance masks) and SMERF (stale-map tokens: 8 sine + 8 cosine frequencies
per coordinate, 6-layer Transformer encoder with 4 heads), over ExelMap's ±25 m field of view on a 100 × 100 BEV
grid.
`tiny` is the same architecture, small enough to train on a laptop CPU in minutes (tests and the demo).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

from exelmap.data.change import DETECTED, Change
from exelmap.data.marks import BOUNDARY_TYPES

PriorMode = Literal["none", "cross_attention", "queries"]

# The prefix of each detected change's fields (`insert_pos_weight`, `insert_flag_threshold`, ...).
_FIELD_PREFIX = {Change.INSERTED: "insert", Change.DELETED: "delete", Change.MARKING: "marking"}


@dataclass(frozen=True)
class ModelConfig:
    """Configuration of the network.

    Args:
        backbone: "resnet50" (torchvision, FPN on C3–C5 plus one extra level), "resnet18", or "tiny" (a 3-stage
            conv net for tests and the demo, 2 levels).
        fpn_channels: channels of every FPN level.
        fpn_levels: FPN levels used by the spatial cross-attention: 3 or 4 for the ResNets (4 adds a stride-2
            conv on the top level), 2 or 3 for `tiny`; one more each with `fpn_start_level` 2.
        fpn_start_level: the finest backbone stage the FPN takes: 3 (C3, stride 8, as LaneSegNet) or 2 (C2, stride
            4; on the demo world it did not place crossings closer, docs/benchmarks.md, "Split hypotheses merged").
        image_size: `(height, width)` every camera image is resized to (K scaled accordingly).
        fov_x, fov_y: half extents of the field of view, metres (ego x forward, y left).
        z_range: `(min, max)` height range of the geometry normalisation, metres.
        pillar_heights: heights (metres, ego frame) of the pillar reference points of each BEV cell.
        bev_h, bev_w: BEV grid size along ego x and ego y.
        dim: width of BEV features, queries and prior tokens.
        ffn_dim: hidden width of the feed-forward blocks.
        heads: attention heads (BEV self-attention, spatial cross-attention, decoder).
        sca_points: sampling points per pillar reference point and level in the spatial cross-attention.
        bev_self_points: sampling points of the BEV deformable self-attention.
        encoder_layers: BEV encoder layers.
        decoder_layers: map decoder layers.
        num_queries: learnable lane-segment queries.
        selected_queries: the last this many queries take their reference position (and a content term) from
            the BEV cells a per-cell class head scores highest, split evenly over the classes: two-stage query
            selection (Deformable DETR, DINO), trained with a focal loss on the cells the current map's elements
            cover (`w_bev`). 0: all queries are learned embeddings (LaneSegNet).
        aux_repeat: with `selected_queries`, training also decodes an auxiliary one-to-many group (H-DETR's hybrid
            matching, MapTRv2's one-to-many): the selected queries `aux_repeat` times over at the top cells of each
            class, with no cell left out for the prior, decoded apart from the main queries and matched to the
            current map's elements each repeated `aux_repeat` times (class, geometry and type losses, `w_aux`).
            It trains the path by which selected queries find elements that the prior lacks (insertions) on every
            element of every frame, not only on the few inserted ones. Not made at inference. 0: off.
        cell_geometry: with `selected_queries`, a per-cell head also regresses, for each class, the whole element
            (centerline and half-width offset, metres from the cell's centre) that covers the cell, trained by L1
            against that element (`w_reg`), and the selected queries start from the regressed elements of their
            cells (detached), as two-stage Deformable DETR's queries start from the encoder's proposal boxes.
            False: from one learned reference shape moved to the cell.
        cell_nms_m: with `cell_geometry`, the selected cells of a class are taken greedily by score, each at
            least this many metres from those before it, measured between their regressed elements' centres
            (non-maximum suppression, so that one element does not take several selected queries). 0: the plain
            top cells.
        lane_ref_points: reference points per boundary for lane attention.
        lane_points_per_ref: sampling points per reference point and head (LaneSegNet: 16 refs × 2 = 32).
        decoder_image_points: > 0: each decoder layer also attends to the camera features directly, after its
            lane attention on the BEV: its lane reference points, at their own heights, are projected into every
            camera, and this many points per reference point, level and head are sampled around them
            (deformable attention on every FPN level, averaged over the cameras that see the query), as DETR3D's
            and Sparse4D's decoders sample the images, so that each query sees the pixels at its own edges
            rather than the BEV's cells (2 m for `tiny`). On the demo world's hour variant it removed most false
            deletions but placed crossings no closer (docs/benchmarks.md, "The decoder reads the cameras at its
            own points"); at the demo's 96 × 128 images and 2000 steps it did not help, so the demo keeps 0.
            Needs images. 0: the decoder reads only the BEV (LaneSegNet, ExelMap).
        edge_refine_points: > 0: the last decoder layer's detections are refined from the camera pixels: at this
            many points along each boundary, a profile of pixels along the boundary's normal on the road (at the
            stale map's ground height, `exelmap.model.refine.on_ground`) is read in every camera, and a head that
            scores every sample shifts each boundary along its normal to their soft-argmax, where the paint's edge
            lies (`exelmap.model.refine`), trained by the geometry loss while the decoder keeps its own on the
            unrefined geometry. On the demo world's hour variant it moved the inserted crossings' edges closer, to
            a median 0.21–0.24 m with the ends, but its frame-level AP (i) cleared the bar of 15 over the no-image
            control on one seed of three (docs/benchmarks.md, "The edge refiner's head", "The profiles read on the
            road"), so no preset or variant uses it. Needs images. 0: the decoder's geometry is the prediction.
        edge_refine_noise_m: with `edge_refine_points`, training also refines every query (the prior's too) from
            its unrefined geometry with each boundary moved along its normal by a uniform draw within ± this many
            metres, learnt on the same matches (denoising, as DN-DETR), so that every matched element teaches the
            refiner, not only the few detections. 0: off.
        edge_refine_ends: with `edge_refine_points`, the refiner also moves each crossing's two ends along its
            direction (its length across the road, where the bars end) from profiles through them, weighed by the
            query's crossing probability (a lane's ends are connectivity breakpoints, not paint); its denoising
            moves the ends of the queries scored as crossings too. On the hour variant's val it moved the found
            insertions' ends closer (median 1.09 → 0.79 and 1.46 → 0.93 m) and raised seed 2's frame-level AP (i)
            but not seed 0's (docs/benchmarks.md, "The crossings' ends"), so no preset or variant uses it. False:
            the ends stay the decoder's.
        edge_refine_turn: with `edge_refine_points` (at least 2), each boundary's shift varies linearly along it:
            the shift from all its profiles at its middle, plus a slope from the difference of its two halves'
            shifts, so that a detection a few degrees off the paint's direction turns onto it
            (`exelmap.model.refine`). On the hour variant's val it put fewer found insertions under 0.5 m on two
            seeds (docs/benchmarks.md, "The profiles read on the road"), so no preset or variant uses it. False:
            each boundary moves rigidly.
        edge_refine_passes: with `edge_refine_points`, the refiner runs this many times, each pass from the last's
            geometry on the ground (the sampling positions detached between passes), so that a detection that
            starts farther off than a profile reaches comes closer in steps; the loss reaches the last pass, the
            denoising stays one pass. On the hour variant's val, a second pass at prediction brought the found
            insertions' edges and ends closer and raised the fused maps' AP (i) on three seeds, but the frame-level
            AP (i) on one of them (docs/benchmarks.md, "The profiles read on the road"). 1: one pass.
        num_points: points per polyline.
        num_classes: element classes (lane, ped_crossing).
        num_boundary_types: boundary types (none, solid, dashed).
        images: False builds the no-image control: the same network without its camera branch (no backbone, no
            spatial cross-attention; the BEV queries see only themselves and the prior), trained and run on the
            same data, so its results are what the stale map alone gives.
        prior_mode: "cross_attention" (ExelMap), "queries" (prior elements initialise decoder queries, as
            Mind-the-Map / M3TR), or "none" (a prior-less LaneSegNet-like model).
        double_cross_attention: prior cross-attention in the decoder too (ExelMap); else only in the BEV
            encoder (SMERF). Only for `prior_mode = "cross_attention"`.
        prior_layers: layers of the stale-map Transformer encoder.
        prior_heads: heads of the stale-map encoder and of the prior cross-attentions.
        prior_frequencies: sine/cosine frequencies per coordinate (half sines, half cosines).
        max_prior_elements: prior elements the network sees per frame, the nearest to the ego; prediction passes the
            others through unjudged (`exelmap.model.train.predict_elements`).
        change_hidden: hidden width of the change heads (one per detected change, `exelmap.data.change.DETECTED`).
        dropout: dropout in attention blocks and change heads.
        loss weights: `w_cls` (focal class), `w_reg` (L1 on 90 values), `w_type` (each boundary type),
            `w_topo` (topology), `w_change` (each change head), `w_bev` (BEV cells, with `selected_queries`),
            `w_aux` (the one-to-many group's losses, with `aux_repeat`), `w_mask` (LaneSegNet's instance masks: with
            `w_mask` > 0 every decoder layer also predicts a BEV mask per query, the product of a query embedding
            with the BEV features, and each matched query of an element the cameras see learns the share of each
            cell its element's outline covers, by cross-entropy and dice, each weighed `w_mask`; LaneSegNet
            weighs them 3 + 3; 0: no mask head), `w_perspective` (perspective supervision, as BEVFormer v2
            supervises its image features directly: with > 0 and images, a head on the finest FPN level predicts,
            on a grid of half its stride, which classes' elements each camera pixel shows (the current map's
            outlines projected, `exelmap.model.geometry.perspective_targets`), by cross-entropy and dice, so that
            the camera features keep where the paint lies to within a few pixels; 0: no such head);
            `focal_alpha`, `focal_gamma`; `insert_pos_weight`, `delete_pos_weight`, `marking_pos_weight`: weight of
            a changed query's term in each change head's cross-entropy (1: calibrated probabilities).
        insert_flag_threshold, delete_flag_threshold, marking_flag_threshold: the head probability from which the
            model flags each change. Predictions flag where their probability is ≥ 0.5
            (`exelmap.data.predictions`), so the model writes σ(logit − logit(t)): the head's odds over those of
            its threshold t (0.5: the head's own probability).
        match_cls, match_reg: Hungarian matching cost weights (focal class cost, L1 geometry cost).
    """

    backbone: str = "resnet50"
    fpn_channels: int = 256
    fpn_levels: int = 4
    fpn_start_level: int = 3
    image_size: tuple[int, int] = (768, 1024)
    fov_x: float = 25.0
    fov_y: float = 25.0
    z_range: tuple[float, float] = (-5.0, 3.0)
    pillar_heights: tuple[float, ...] = (-2.0, -0.5, 1.0, 2.5)
    bev_h: int = 100
    bev_w: int = 100
    dim: int = 256
    ffn_dim: int = 512
    heads: int = 8
    sca_points: int = 2
    bev_self_points: int = 4
    encoder_layers: int = 3
    decoder_layers: int = 6
    num_queries: int = 200
    selected_queries: int = 0
    aux_repeat: int = 0
    cell_geometry: bool = False
    cell_nms_m: float = 0.0
    lane_ref_points: int = 8
    lane_points_per_ref: int = 2
    decoder_image_points: int = 0
    edge_refine_points: int = 0
    edge_refine_noise_m: float = 0.0
    edge_refine_ends: bool = False
    edge_refine_turn: bool = False
    edge_refine_passes: int = 1
    num_points: int = 10
    num_classes: int = 2
    num_boundary_types: int = len(BOUNDARY_TYPES)
    images: bool = True
    prior_mode: PriorMode = "cross_attention"
    double_cross_attention: bool = True
    prior_layers: int = 6
    prior_heads: int = 4
    prior_frequencies: int = 16
    max_prior_elements: int = 200
    change_hidden: int = 256
    dropout: float = 0.1
    w_cls: float = 1.5
    w_reg: float = 0.025
    w_type: float = 0.1
    w_topo: float = 5.0
    w_change: float = 1.5
    w_bev: float = 1.0
    w_aux: float = 1.0
    w_mask: float = 0.0
    w_perspective: float = 0.0
    insert_pos_weight: float = 1.0
    delete_pos_weight: float = 1.0
    marking_pos_weight: float = 1.0
    insert_flag_threshold: float = 0.5
    delete_flag_threshold: float = 0.5
    marking_flag_threshold: float = 0.5
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match_cls: float = 1.5
    match_reg: float = 0.025

    def pos_weight(self, change: Change) -> float:
        """The positive weight of `change`'s head (`insert_pos_weight`, ...)."""
        return getattr(self, f"{_FIELD_PREFIX[change]}_pos_weight")

    def flag_threshold(self, change: Change) -> float:
        """The head probability from which `change` is flagged (`insert_flag_threshold`, ...)."""
        return getattr(self, f"{_FIELD_PREFIX[change]}_flag_threshold")

    def with_flag_thresholds(self, thresholds: dict[Change, float]) -> ModelConfig:
        """This config with the flag thresholds of `thresholds` (the others kept); validated.

        Raises:
            ValueError: a threshold outside (0, 1).
        """
        config = replace(self, **{f"{_FIELD_PREFIX[c]}_flag_threshold": float(t) for c, t in thresholds.items()})
        config.validate()
        return config

    @property
    def prior_slots(self) -> int:
        """The leading query slots that hold the prior's elements (`prior_mode = "queries"`: the stale map's own
        geometry, judged but not detected), else 0; the detecting queries follow."""
        return self.max_prior_elements if self.prior_mode == "queries" else 0

    def without_images(self) -> ModelConfig:
        """The no-image control of this network: the same config without its camera branch (`images` false and
        the options that read or supervise the cameras off), so that it builds the same modules in the same
        order as the image network minus those that see the cameras."""
        return replace(
            self,
            images=False,
            w_perspective=0.0,
            decoder_image_points=0,
            edge_refine_points=0,
            edge_refine_noise_m=0.0,
            edge_refine_ends=False,
            edge_refine_turn=False,
            edge_refine_passes=1,
        )

    def validate(self) -> None:
        if self.prior_mode not in ("none", "cross_attention", "queries"):
            raise ValueError(f"prior_mode must be none, cross_attention or queries, got {self.prior_mode!r}")
        if self.num_boundary_types != len(BOUNDARY_TYPES):
            raise ValueError(f"num_boundary_types must be {len(BOUNDARY_TYPES)} (exelmap.data.marks.BOUNDARY_TYPES)")
        if not (math.isfinite(self.fov_x) and math.isfinite(self.fov_y) and self.fov_x > 0 and self.fov_y > 0):
            raise ValueError(f"fov_x and fov_y must be finite and positive, got {self.fov_x} and {self.fov_y}")
        if self.backbone not in ("resnet50", "resnet18", "tiny"):
            raise ValueError(f"unknown backbone {self.backbone!r}")
        if self.fpn_start_level not in (2, 3):
            raise ValueError(f"fpn_start_level must be 2 (C2) or 3 (C3), got {self.fpn_start_level}")
        if self.fpn_channels != self.dim:
            raise ValueError(f"fpn_channels ({self.fpn_channels}) must equal dim ({self.dim})")
        if self.dim % self.heads or self.dim % self.prior_heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads} and prior_heads")
        if self.selected_queries < 0 or self.selected_queries % self.num_classes:
            raise ValueError(f"selected_queries must be a multiple of num_classes, got {self.selected_queries}")
        if self.aux_repeat < 0 or (self.aux_repeat and not self.selected_queries):
            raise ValueError(f"aux_repeat must be >= 0 and needs selected_queries, got {self.aux_repeat}")
        if self.cell_geometry and not self.selected_queries:
            raise ValueError("cell_geometry needs selected_queries")
        if self.w_mask < 0:
            raise ValueError(f"w_mask must be >= 0, got {self.w_mask}")
        if self.w_perspective < 0 or (self.w_perspective and not self.images):
            raise ValueError(f"w_perspective must be >= 0 and needs images, got {self.w_perspective}")
        if self.decoder_image_points < 0 or (self.decoder_image_points and not self.images):
            raise ValueError(f"decoder_image_points must be >= 0 and needs images, got {self.decoder_image_points}")
        if self.edge_refine_points < 0 or (self.edge_refine_points and not self.images):
            raise ValueError(f"edge_refine_points must be >= 0 and needs images, got {self.edge_refine_points}")
        if self.edge_refine_noise_m < 0 or (self.edge_refine_noise_m and not self.edge_refine_points):
            raise ValueError(
                f"edge_refine_noise_m must be >= 0 and needs edge_refine_points, got {self.edge_refine_noise_m}"
            )
        if self.edge_refine_ends and not self.edge_refine_points:
            raise ValueError("edge_refine_ends needs edge_refine_points")
        if self.edge_refine_turn and self.edge_refine_points < 2:
            raise ValueError(f"edge_refine_turn needs edge_refine_points >= 2, got {self.edge_refine_points}")
        if self.edge_refine_passes < 1 or (self.edge_refine_passes > 1 and not self.edge_refine_points):
            raise ValueError(
                f"edge_refine_passes must be >= 1 and more needs edge_refine_points, got {self.edge_refine_passes}"
            )
        if self.cell_nms_m < 0 or (self.cell_nms_m and not self.cell_geometry):
            raise ValueError(f"cell_nms_m must be >= 0 and needs cell_geometry, got {self.cell_nms_m}")
        for change in DETECTED:
            weight, threshold = self.pos_weight(change), self.flag_threshold(change)
            if not weight > 0:
                raise ValueError(f"{change.noun}: the positive weight must be > 0, got {weight}")
            if not 0 < threshold < 1:
                raise ValueError(f"{change.noun}: the flag threshold must be in (0, 1), got {threshold}")
        free = self.num_queries - self.selected_queries
        if free < 0:
            raise ValueError("selected_queries must be <= num_queries")
        if self.prior_mode == "queries" and (
            self.max_prior_elements > free or self.max_prior_elements >= self.num_queries
        ):
            raise ValueError(
                "prior_mode 'queries' needs max_prior_elements <= num_queries - selected_queries and < num_queries"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Rebuild from `to_dict` output (lists become tuples); unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(w_mask=3.0),  # LaneSegNet's instance masks, 3 + 3
    "tiny": ModelConfig(
        backbone="tiny",
        fpn_channels=64,
        fpn_levels=2,
        image_size=(96, 128),
        bev_h=25,
        bev_w=25,
        dim=64,
        ffn_dim=128,
        heads=4,
        sca_points=2,
        bev_self_points=4,
        encoder_layers=2,
        decoder_layers=2,
        num_queries=30,
        lane_ref_points=4,
        lane_points_per_ref=2,
        prior_layers=2,
        prior_heads=4,
        max_prior_elements=30,
        change_hidden=64,
    ),
}
