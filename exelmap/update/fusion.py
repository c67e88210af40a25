"""Log-level fusion: frame-level change detections become one answer per physical element, in the city frame.

The paper stops at per-frame outputs; a map maintainer wants, per drive, which elements changed, where, how sure,
and seen in how many frames. Rules (`docs/format.md`, "update"):

- **Detections.** A predicted element counts when its score σ ≥ `min_score` (the ε of strategies (a)–(f)); it
  flags an insertion (deletion) when `p_insert` (`p_delete`) ≥ 0.5.
- **Insertions** (elements the stale map lacks). Flagged detections are moved to the city frame with their frame's
  `city_SE3_ego` and associated across frames greedily, in time order: a detection joins the hypothesis of the same
  class whose outline it overlaps most, if the overlap reaches `assoc_overlap`, else it starts a new one. Overlap is
  the intersection over the smaller polygon, so a piece the field of view cut off still joins its whole element.
  A crossing hypothesis joins its detections into one crossing, robust to their noise: each edge is a straight
  segment along the principal axis of the detections' points of that edge (each detection's about its own mean),
  at their median offset, from the median of their starts to the median of their ends, where an end that lies at
  its frame's field-of-view edge does not count (so that frames seeing different parts of it add up to the whole);
  a lane one keeps its largest detection (the least cut by the field of view). Crossing hypotheses whose joined
  crossings overlap by `merge_overlap` and run parallel (within `PARALLEL_MAX_ANGLE_DEG`) are then one crossing,
  joined again from all their detections: detections a metre or two apart, each overlapping the first one less
  than `assoc_overlap`, had split it. Two crossings of a map overlap only where they meet at an angle, at
  intersection corners, and there by little; so hypotheses whose crossings overlap by `fragment_overlap` are one
  crossing whatever their directions: pieces of it the network drew at another angle (edges along the road), each
  flagged in a few frames only, had split it into hypotheses none of which reached `min_confidence`.
- **Heights.** An inserted element lies on the road the stale map's lanes record: its heights are that surface's
  (linear over a triangulation of the lanes' boundary points) wherever it lies over them within `SURFACE_SNAP_M`
  of its detected height, the detections' elsewhere (off the lanes, or where the triangulation spans two levels,
  under a bridge). In the real AV2 fixture maps, crossing points lie a median 1–5 cm (90 % within 15 cm) from that
  surface, nearer than a camera network regresses height.
- **Deletions** (stale elements the world no longer has) and **marking changes** (stale lanes the world paints
  with another boundary type). Each stale element is matched, in every frame whose prior holds it, to the predicted
  element of its class that overlaps it most (ego frame, overlap ≥ `assoc_overlap`). A marking change's sides and
  new types are, per side, the type most of the flagging frames' matched predictions give it.
- **Evidence** comes only from the frames in whose field of view the element lies: the frames whose prior holds
  it (deletions, marking changes), or whose ±fov box holds the joined outline's centroid (insertions). An element that
  has left the view is no evidence either way.
- **Votes.** In each of those frames: for an insertion, the highest `p_insert` among the frame's detections that
  overlap the hypothesis' joined outline, or that it is joined from (0 when nothing there: the model did not see
  it); for a deletion (marking change),
  `p_delete` (`p_marking`) of the matched prediction (0 when none matched: nothing claims it changed).
  Unflagged predictions and unmatched prior elements thus argue for "unchanged".
- **Weights.** A frame's vote counts as much as its cameras see of the element (`weigh_by_view`): the element's
  area in the frame's images (`image_area`), over the largest of its frames of evidence. A crossing 25 m ahead,
  a few pixels high, or under the car, where no camera looks, says little either way; the frame that sees it best
  weighs 1. Frames without camera records (a log without `calibration/`) weigh 1 each.
- **Confidence** = the weighted mean vote over the frames of evidence (0 when no camera of them sees the element);
  a hypothesis is **accepted** when at least `min_frames` frames flag it and its confidence reaches
  `min_confidence`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Delaunay

from exelmap.data.change import SIDE_BITS, Change
from exelmap.data.elements import LANE, PED_CROSSING, MapElements
from exelmap.data.marks import BOUNDARY_TYPES
from exelmap.data.predictions import FLAG_THRESHOLD, FrameElements, outlines
from exelmap.errors import UsageError
from exelmap.eval.visibility import MIN_DEPTH_M

CLIP_TOLERANCE_M = 0.5  # a detected point this close to its frame's field-of-view edge may be cut there
# Two crossing directions count as parallel when closer to parallel than to perpendicular. Two crossings of one map
# overlap only where they meet at an angle (at intersection corners; in the real AV2 fixture maps by up to 0.16 of
# the smaller one, at 55-90 degrees), so only parallel hypotheses are merged at `merge_overlap` (others at the larger
# `fragment_overlap`), and a joined crossing leaves out the detections not parallel to its largest one.
PARALLEL_MAX_ANGLE_DEG = 45.0
# An inserted point takes the stale lanes' surface height when its detected height is this close to it; farther, the
# surface there is not its road (a triangle spanning a bridge and the road under it) and the detection stays.
SURFACE_SNAP_M = 1.0
VIEW_SAMPLES = 6  # samples across an element (by its P points along) for its image area


@dataclass(frozen=True)
class FusionConfig:
    """Settings of the log-level fusion (see module docstring).

    Args:
        min_score: detections with a lower element score are ignored.
        assoc_overlap: overlap (intersection over the smaller polygon) that makes two detections, or a detection
            and a stale element, one element.
        merge_overlap: overlap at which two parallel crossing hypotheses, each joined from its detections, are one
            crossing.
        fragment_overlap: overlap at which two crossing hypotheses are one crossing whatever their directions:
            pieces of one crossing that the network drew at another angle. Crossings of a map overlap only at
            their corners, in the real AV2 fixture maps by at most 0.16.
        min_frames: frames that must flag a change for it to be accepted.
        min_confidence: weighted mean vote over the frames of evidence needed to accept a change.
        weigh_by_view: weigh each frame's vote by the element's image area in its cameras (else all weigh 1).
        online: the updated map seen from each frame (`UPDATE_DIR/predictions.parquet`) is fused from that frame
            and the frames before it only, as a vehicle driving the log would hold it then
            (`exelmap.update.update.online_frames`); the change report and the updated AV2 maps still fuse the
            whole log. Off: every frame sees the whole log's answer.
    """

    min_score: float = 0.3
    assoc_overlap: float = 0.5
    merge_overlap: float = 0.1
    fragment_overlap: float = 0.25
    min_frames: int = 2
    min_confidence: float = 0.5
    weigh_by_view: bool = True
    online: bool = False

    def validate(self) -> None:
        """Raise `UsageError` for values outside their ranges."""
        for name in ("min_score", "assoc_overlap", "merge_overlap", "fragment_overlap", "min_confidence"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise UsageError(f"{name} must be within [0, 1], got {value}")
        for name in ("assoc_overlap", "merge_overlap", "fragment_overlap"):
            if getattr(self, name) == 0.0:
                raise UsageError(f"{name} must be above 0")
        if self.min_frames < 1:
            raise UsageError(f"min_frames must be at least 1, got {self.min_frames}")

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class FusedChange:
    """One change hypothesis of a log, in the city frame.

    Args:
        log_id: the log.
        change: `Change.INSERTED`, `Change.DELETED` or `Change.MARKING` (a lane).
        kind: 0 lane, 1 ped_crossing.
        element_id: the stale element (deletions), or -1 until the updated map gives it an id (insertions).
        points: `(3, P, 3)` centerline, left and right boundary, city frame (the stale element's, or the largest
            detection's).
        confidence: weighted mean vote over the frames of evidence.
        votes: per frame of evidence, `(timestamp_ns, vote)`.
        weights: per frame of evidence, the weight of its vote in [0, 1]; empty: each weighs 1.
        frames_seen: frames that flag the change.
        accepted: whether the change passes `min_frames` and `min_confidence`.
        changed_sides: for a marking change, the boundaries whose type the flagging predictions changed
            (`LEFT_SIDE` | `RIGHT_SIDE` bits; 0 when they kept both: the change cannot be written to the map).
        new_types: for a marking change, the element's `(left, right)` boundary types in the current world.
    """

    log_id: str
    change: Change
    kind: int
    element_id: int
    points: NDArray[np.float64]
    confidence: float = 0.0
    votes: list[tuple[int, float]] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    frames_seen: int = 0
    accepted: bool = False
    changed_sides: int = 0
    new_types: tuple[int, int] | None = None

    @property
    def frames_visible(self) -> int:
        return len(self.votes)

    def seen_timestamps(self) -> list[int]:
        return [t for t, v in self.votes if v >= FLAG_THRESHOLD]

    def outline(self) -> shapely.Polygon:
        """The element's polygon (left boundary, then the right one reversed), city frame."""
        return outlines(self.points[None])[0]

    def to_record(self) -> dict[str, Any]:
        """A JSON-able record (`update.json`)."""
        seen = self.seen_timestamps()
        return {
            "log_id": self.log_id,
            "change": self.change.name.lower(),
            "kind": int(self.kind),
            "element_id": int(self.element_id),
            "confidence": round(float(self.confidence), 6),
            "frames_seen": self.frames_seen,
            "frames_visible": self.frames_visible,
            "first_timestamp_ns": seen[0] if seen else None,
            "last_timestamp_ns": seen[-1] if seen else None,
            "accepted": self.accepted,
            "points": np.round(self.points, 4).tolist(),
            "votes": [[int(t), round(float(v), 6)] for t, v in self.votes],
            "vote_weights": [round(float(w), 6) for w in self.weights],
            "changed_sides": self.changed_sides,
            "new_types": None if self.new_types is None else list(self.new_types),
        }

    @staticmethod
    def from_record(r: dict[str, Any]) -> FusedChange:
        return FusedChange(
            log_id=r["log_id"],
            change=Change[r["change"].upper()],
            kind=int(r["kind"]),
            element_id=int(r["element_id"]),
            points=np.asarray(r["points"], dtype=np.float64),
            confidence=float(r["confidence"]),
            votes=[(int(t), float(v)) for t, v in r["votes"]],
            weights=[float(w) for w in r.get("vote_weights", [])],
            frames_seen=int(r["frames_seen"]),
            accepted=bool(r["accepted"]),
            changed_sides=int(r["changed_sides"]),
            new_types=None if r["new_types"] is None else (int(r["new_types"][0]), int(r["new_types"][1])),
        )


def to_city(points: NDArray[np.float64], city_SE3_ego: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(N, 3, P, 3)` ego-frame polylines → city frame, with `(N, 4, 4)` poses (one per element)."""
    rotated = np.einsum("nij,nkpj->nkpi", city_SE3_ego[:, :3, :3], points)
    return rotated + city_SE3_ego[:, None, None, :3, 3]


def overlap(a: NDArray[np.object_], b: NDArray[np.object_]) -> NDArray[np.float64]:
    """Element-wise intersection over the smaller area of two equally long polygon arrays (0 for empty ones)."""
    smaller = np.minimum(shapely.area(a), shapely.area(b))
    return np.where(smaller > 0, shapely.area(shapely.intersection(a, b)) / np.maximum(smaller, 1e-12), 0.0)


@dataclass(frozen=True)
class Rigs:
    """The cameras of a log's frames as arrays, frames with fewer cameras padded (`present` false).

    Args:
        K: `(F, C, 3, 3)` intrinsics (pixels); ego_SE3_cam: `(F, C, 4, 4)` (camera frame x right, y down, z
            forward); size: `(F, C, 2)` image width and height (pixels); present: `(F, C)`.
    """

    K: NDArray[np.float64]
    ego_SE3_cam: NDArray[np.float64]
    size: NDArray[np.float64]
    present: NDArray[np.bool_]

    @staticmethod
    def from_records(records: list[list[dict[str, Any]]]) -> Rigs | None:
        """From the frames' `cameras` records (prepare's frames); None when no frame has one."""
        c = max((len(r) for r in records), default=0)
        if c == 0:
            return None
        f = len(records)
        K, cam, size = np.zeros((f, c, 3, 3)), np.tile(np.eye(4), (f, c, 1, 1)), np.zeros((f, c, 2))
        present = np.zeros((f, c), dtype=bool)
        for i, frame in enumerate(records):
            for j, r in enumerate(frame):
                K[i, j] = np.asarray(r["K"], dtype=np.float64).reshape(3, 3)
                cam[i, j] = np.asarray(r["ego_SE3_cam"], dtype=np.float64).reshape(4, 4)
                size[i, j] = (r["width"], r["height"])
                present[i, j] = True
        return Rigs(K, cam, size, present)

    def take(self, frames: NDArray[np.int64]) -> Rigs:
        return Rigs(self.K[frames], self.ego_SE3_cam[frames], self.size[frames], self.present[frames])


def image_area(points: NDArray[np.float64], ego_SE3_city: NDArray[np.float64], rigs: Rigs) -> NDArray[np.float64]:
    """`(F,)` pixels an element covers in each frame's images, counted in its best camera.

    The element `(3, P, 3)` (city frame; its left and right boundaries span it) is sampled at the middles of a grid
    of `VIEW_SAMPLES` strips across by P - 1 along, each sample standing for an equal share dA of its area. A
    ground patch dA at depth z, a height h below or above the camera, covers f_x f_y dA h / z³ pixels (the
    Jacobian of a pinhole's view of a plane); a sample counts in the camera that shows it largest, and only where
    it projects into that camera's image. `ego_SE3_city` `(F, 4, 4)` and `rigs` hold the F frames.
    """
    s = ((np.arange(VIEW_SAMPLES) + 0.5) / VIEW_SAMPLES)[:, None, None]  # the middles of equal strips
    left, right = ((points[k, :-1] + points[k, 1:]) / 2 for k in (1, 2))
    city = (left[None] * (1.0 - s) + right[None] * s).reshape(-1, 3)  # (S, 3)
    d_area = float(shapely.area(outlines(points[None]))[0]) / len(city)
    ego = np.einsum("fij,sj->fsi", ego_SE3_city[:, :3, :3], city) + ego_SE3_city[:, None, :3, 3]  # (F, S, 3)
    rotation, origin = rigs.ego_SE3_cam[..., :3, :3], rigs.ego_SE3_cam[..., :3, 3]  # (F, C, 3, 3), (F, C, 3)
    relative = ego[:, None] - origin[:, :, None]  # (F, C, S, 3), ego axes
    p = np.einsum("fcij,fcsi->fcsj", rotation, relative)  # camera frame
    z = p[..., 2]
    uv = np.einsum("fcij,fcsj->fcsi", rigs.K, p)[..., :2] / np.maximum(z, 1e-9)[..., None]
    inside = (z > MIN_DEPTH_M) & rigs.present[..., None]
    inside &= (uv >= 0).all(-1) & (uv < rigs.size[:, :, None]).all(-1)
    focal = rigs.K[..., 0, 0] * rigs.K[..., 1, 1]  # (F, C)
    pixels = focal[..., None] * d_area * np.abs(relative[..., 2]) / np.maximum(z, MIN_DEPTH_M) ** 3
    return np.where(inside, pixels, 0.0).max(axis=1).sum(axis=1)


def _view_weights(
    points: NDArray[np.float64],
    frames: NDArray[np.int64],
    ego_SE3_city: NDArray[np.float64],
    rigs: Rigs | None,
    config: FusionConfig,
) -> list[float]:
    """The weights of the votes of `frames` on an element `(3, P, 3)` (city frame): its image area in each, over
    the largest; empty (each weighs 1) without `weigh_by_view` or where a frame has no camera."""
    if not config.weigh_by_view or rigs is None or len(frames) == 0 or not rigs.present[frames].any(axis=1).all():
        return []
    area = image_area(points, ego_SE3_city[frames], rigs.take(frames))
    top = float(area.max())
    return (area / top if top > 0 else area).tolist()


def fuse_log(
    log_id: str,
    timestamps: NDArray[np.int64],
    city_SE3_ego: NDArray[np.float64],
    prior: FrameElements,
    prior_ids: NDArray[np.int64],
    pred: FrameElements,
    stale: MapElements,
    fov: tuple[float, float],
    config: FusionConfig,
    rigs: Rigs | None = None,
    surface: RoadSurface | None = None,
) -> list[FusedChange]:
    """The change hypotheses of one log (see module docstring), insertions first, each with its votes.

    Args:
        timestamps: `(F,)` frame times.
        city_SE3_ego: `(F, 4, 4)` frame poses.
        prior: the frames' stale-map pieces (ego frame); `prior_ids` `(N,)` their stale element ids.
        pred: the frames' predicted elements (ego frame), aligned to the same frames.
        stale: the stale map (city frame, full resolution).
        fov: `(fov_x, fov_y)` half extents of the field of view.
        rigs: the frames' cameras, for the votes' weights; None: each frame weighs 1.
        surface: `road_surface(stale)`, where the caller fuses the same log more than once.
    """
    detections = pred.score >= config.min_score
    ego_SE3_city = np.linalg.inv(city_SE3_ego)
    insertions = _insertions(log_id, timestamps, city_SE3_ego, ego_SE3_city, rigs, pred, detections, fov, config)
    if insertions:
        heights = on_surface(np.stack([c.points for c in insertions]), surface or road_surface(stale))
        for change, points in zip(insertions, heights, strict=True):
            change.points = points
    return [
        *insertions,
        *_stale_changes(log_id, timestamps, ego_SE3_city, rigs, prior, prior_ids, pred, detections, stale, config),
    ]


@dataclass(frozen=True)
class RoadSurface:
    """Heights linear over triangles: `corners` `(T, 3, 3)` (city frame), with a tree of their ground-plane
    outlines to find the triangle under a point.

    Heights are interpolated in numpy, not with scipy's `LinearNDInterpolator`: its barycentric transforms go
    through threaded BLAS/LAPACK, which took 2–13 s per triangulation on a 2-core machine busy with training.
    """

    corners: NDArray[np.float64]
    tree: shapely.STRtree

    def __call__(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """The heights at `xy` `(M, 2)`; NaN where no triangle lies under the point."""
        point, triangle = self.tree.query(shapely.points(xy), predicate="intersects")
        a, b, c = (self.corners[triangle, k] for k in range(3))  # (H, 3) each
        p = xy[point]
        ab, ac, ap = b[:, :2] - a[:, :2], c[:, :2] - a[:, :2], p - a[:, :2]
        det = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]  # never 0: flat triangles were dropped
        u = (ap[:, 0] * ac[:, 1] - ap[:, 1] * ac[:, 0]) / det
        v = (ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]) / det
        z = np.full(len(xy), np.nan)
        z[point] = (1.0 - u - v) * a[:, 2] + u * b[:, 2] + v * c[:, 2]  # on a shared edge: either triangle's
        return z


def road_surface(stale: MapElements) -> RoadSurface | None:
    """The road surface of the stale map: heights linear over a Delaunay triangulation of its lanes' boundary
    points (city frame); None when it has fewer than 3 such points, or all on one line."""
    lanes = stale.take(np.nonzero(stale.kind == LANE)[0])
    points = np.unique(np.concatenate([lanes.left, lanes.right]), axis=0)  # (N, 3)
    if len(points) < 3 or np.linalg.matrix_rank(points[:, :2] - points[0, :2]) < 2:
        return None
    corners = points[Delaunay(points[:, :2]).simplices]  # (T, 3, 3)
    ab, ac = corners[:, 1, :2] - corners[:, 0, :2], corners[:, 2, :2] - corners[:, 0, :2]
    area2 = np.abs(ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])
    corners = corners[area2 > 1e-9 * max(float(area2.max()), 1e-300)]  # qhull's flat slivers of collinear points
    return RoadSurface(corners, shapely.STRtree(shapely.polygons(corners[:, :, :2])))


def on_surface(points: NDArray[np.float64], surface: RoadSurface | None) -> NDArray[np.float64]:
    """`points` `(..., 3)` (city frame) with the heights of `surface` wherever it covers them within
    `SURFACE_SNAP_M` of their own, their own elsewhere."""
    if surface is None:
        return points
    z = surface(points[..., :2].reshape(-1, 2)).reshape(points.shape[:-1])
    near = np.abs(z - points[..., 2]) <= SURFACE_SNAP_M  # False where z is NaN (off the lanes)
    return np.concatenate([points[..., :2], np.where(near, z, points[..., 2])[..., None]], axis=-1)


def _insertions(
    log_id: str,
    timestamps: NDArray[np.int64],
    poses: NDArray[np.float64],
    ego_SE3_city: NDArray[np.float64],
    rigs: Rigs | None,
    pred: FrameElements,
    detections: NDArray[np.bool_],
    fov: tuple[float, float],
    config: FusionConfig,
) -> list[FusedChange]:
    frame_of = pred.frame_index()
    candidates = np.nonzero(detections)[0]
    if len(candidates) == 0:
        return []
    city = to_city(pred.points[candidates], poses[frame_of[candidates]])
    polygons = outlines(city)
    areas = shapely.area(polygons)
    flagged = pred.p_change[:, Change.INSERTED.column][candidates] >= FLAG_THRESHOLD
    members: list[list[int]] = []  # per hypothesis, indices into `candidates`
    representative: list[int] = []
    for j in np.nonzero(flagged)[0]:  # frame-major: time order
        same = [h for h, r in enumerate(representative) if pred.kind[candidates[r]] == pred.kind[candidates[j]]]
        shared = overlap(np.full(len(same), polygons[j]), polygons[[representative[h] for h in same]]) if same else []
        best = int(np.argmax(shared)) if len(shared) else -1
        if best >= 0 and shared[best] >= config.assoc_overlap:
            h = same[best]
            members[h].append(j)
            if areas[j] > areas[representative[h]]:
                representative[h] = j
        else:
            members.append([j])
            representative.append(int(j))

    def join(mine: list[int]) -> NDArray[np.float64]:
        return _hypothesis_geometry(pred, candidates, city, areas, mine, fov)

    members, geometry = _merge_crossings(members, [join(m) for m in members], pred.kind[candidates], join, config)
    fused = []
    p_insert = pred.p_change[:, Change.INSERTED.column][candidates]
    for mine, points in zip(members, geometry, strict=True):
        mine = np.asarray(mine)
        rep = int(mine[np.argmax(areas[mine])])
        kind = int(pred.kind[candidates[rep]])
        shape = outlines(points[None])[0]
        centroid = shape.centroid
        c = np.array([centroid.x, centroid.y, points[:, :, 2].mean(), 1.0])
        in_view = np.abs((ego_SE3_city @ c)[:, :2]) <= np.asarray(fov)
        visible = np.nonzero(in_view.all(axis=1))[0]
        # Votes: in each frame of evidence, the highest p_insert among the detections overlapping the hypothesis.
        same_kind = np.nonzero(pred.kind[candidates] == kind)[0]
        near = same_kind[overlap(np.full(len(same_kind), shape), polygons[same_kind]) >= config.assoc_overlap]
        near = np.union1d(near, mine)
        vote = np.zeros(len(poses))
        np.maximum.at(vote, frame_of[candidates[near]], p_insert[near])
        seen_frames = set(frame_of[candidates[mine]].tolist())
        evidence = sorted(set(visible.tolist()) | seen_frames)
        change = FusedChange(log_id, Change.INSERTED, kind, -1, points)
        change.votes = [(int(timestamps[f]), float(vote[f])) for f in evidence]
        change.weights = _view_weights(points, np.asarray(evidence), ego_SE3_city, rigs, config)
        change.frames_seen = len(seen_frames)
        _decide(change, config)
        fused.append(change)
    return fused


def _hypothesis_geometry(
    pred: FrameElements,
    candidates: NDArray[np.int64],
    city: NDArray[np.float64],
    areas: NDArray[np.float64],
    members: list[int],
    fov: tuple[float, float],
) -> NDArray[np.float64]:
    """`(3, P, 3)` city-frame polylines of an insertion hypothesis from its member detections (indices into
    `candidates`): a crossing joined from its views, a lane its largest detection (the least cut by the view)."""
    mine = np.asarray(members)
    largest = int(np.argmax(areas[mine]))
    if pred.kind[candidates[mine[0]]] != PED_CROSSING:
        return city[mine[largest]]
    ego = pred.points[candidates[mine]]
    cut = (np.abs(ego[..., 0]) >= fov[0] - CLIP_TOLERANCE_M) | (np.abs(ego[..., 1]) >= fov[1] - CLIP_TOLERANCE_M)
    return _crossing_from_views(city[mine], largest, cut)


def _merge_crossings(
    members: list[list[int]],
    geometry: list[NDArray[np.float64]],
    kind: NDArray[np.int64],
    join: Callable[[list[int]], NDArray[np.float64]],
    config: FusionConfig,
) -> tuple[list[list[int]], list[NDArray[np.float64]]]:
    """Crossing hypotheses (`members`: detection indices, `kind` per detection) whose `geometry` outlines overlap
    by `merge_overlap` or more and run within `PARALLEL_MAX_ANGLE_DEG` of each other, or by `fragment_overlap` or
    more at any angle, are one crossing: merged, and `join`ed again from all their detections, until none are left
    to merge."""
    while True:
        crossing = np.array([h for h, m in enumerate(members) if kind[m[0]] == PED_CROSSING])
        if len(crossing) < 2:
            return members, geometry
        points = np.stack([geometry[h] for h in crossing])  # (H, 3, P, 3)
        shapes, direction = outlines(points), _long_axis(points)
        a, b = np.triu_indices(len(crossing), k=1)
        parallel = np.abs(np.sum(direction[a] * direction[b], axis=1)) >= np.cos(np.radians(PARALLEL_MAX_ANGLE_DEG))
        shared = overlap(shapes[a], shapes[b])
        touching = (parallel & (shared >= config.merge_overlap)) | (shared >= config.fragment_overlap)
        if not touching.any():
            return members, geometry
        graph = coo_matrix(
            (np.ones(touching.sum()), (crossing[a[touching]], crossing[b[touching]])), (len(members),) * 2
        )
        groups = connected_components(graph, directed=False)[1]
        merged_members, merged_geometry = [], []
        for g in np.unique(groups):
            hs = np.nonzero(groups == g)[0]
            if len(hs) == 1:
                merged_members.append(members[hs[0]])
                merged_geometry.append(geometry[hs[0]])
            else:
                joined = sorted(j for h in hs for j in members[h])
                merged_members.append(joined)
                merged_geometry.append(join(joined))
        members, geometry = merged_members, merged_geometry


def _long_axis(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """`(N, 2)` unit principal axis of the boundary points of `(N, 3, P, 3)` crossings: the axis across the road,
    whichever of its sides a detection calls its edges."""
    xy = points[:, 1:, :, :2].reshape(len(points), -1, 2)
    xy = xy - xy.mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("npi,npj->nij", xy, xy))[1][:, :, -1]  # eigenvector of the largest eigenvalue


def _stale_changes(
    log_id: str,
    timestamps: NDArray[np.int64],
    ego_SE3_city: NDArray[np.float64],
    rigs: Rigs | None,
    prior: FrameElements,
    prior_ids: NDArray[np.int64],
    pred: FrameElements,
    detections: NDArray[np.bool_],
    stale: MapElements,
    config: FusionConfig,
) -> list[FusedChange]:
    """Votes of every stale element that at least one frame flags deleted, or (a lane) with a boundary retyped."""
    matched = _best_matches(prior, pred, detections, config)  # per prior piece, its prediction or -1
    prior_frame = prior.frame_index()
    row_of = {int(e): k for k, e in enumerate(stale.element_id.tolist())}
    fused = []
    for change in (Change.DELETED, Change.MARKING):
        piece_vote = np.zeros(len(prior))
        ok = (matched >= 0) & ((prior.kind == LANE) if change == Change.MARKING else True)
        piece_vote[ok] = pred.p_change[matched[ok], change.column]
        for element_id in np.unique(prior_ids[piece_vote >= FLAG_THRESHOLD]).tolist():
            pieces = np.nonzero(prior_ids == element_id)[0]
            frames = np.unique(prior_frame[pieces])
            vote = np.zeros(prior.num_frames)
            np.maximum.at(vote, prior_frame[pieces], piece_vote[pieces])
            k = row_of[int(element_id)]
            center, left, right = stale.take(np.array([k])).fixed_polylines(prior.points.shape[2])
            points = np.stack([center[0], left[0], right[0]])
            fc = FusedChange(log_id, change, int(stale.kind[k]), int(element_id), points)
            fc.votes = [(int(timestamps[f]), float(vote[f])) for f in frames]
            fc.weights = _view_weights(points, frames, ego_SE3_city, rigs, config)
            fc.frames_seen = int(np.sum(vote[frames] >= FLAG_THRESHOLD))
            if change == Change.MARKING:
                flagged = pieces[piece_vote[pieces] >= FLAG_THRESHOLD]
                fc.changed_sides, fc.new_types = _retyped_sides(
                    (int(stale.left_type[k]), int(stale.right_type[k])), pred, matched[flagged]
                )
            _decide(fc, config)
            fused.append(fc)
    return fused


def _best_matches(
    prior: FrameElements, pred: FrameElements, detections: NDArray[np.bool_], config: FusionConfig
) -> NDArray[np.int64]:
    """`(len(prior),)`: per prior piece, the detection of its frame and class that overlaps it most (ego frame,
    overlap >= `assoc_overlap`), or -1."""
    prior_polygons = outlines(prior.points)
    pred_polygons = np.full(len(pred), None, dtype=object)
    pred_polygons[detections] = outlines(pred.points[detections])  # only detections: make_valid is costly
    # All (prior piece, prediction) pairs of the same frame and class, with their overlap.
    pairs_prior, pairs_pred = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for f in range(prior.num_frames):
        p = np.arange(prior.frame_offsets[f], prior.frame_offsets[f + 1])
        q = np.arange(pred.frame_offsets[f], pred.frame_offsets[f + 1])
        q = q[detections[q]]
        pp, qq = np.meshgrid(p, q, indexing="ij")
        same = prior.kind[pp] == pred.kind[qq]
        pairs_prior.append(pp[same])
        pairs_pred.append(qq[same])
    a, b = np.concatenate(pairs_prior), np.concatenate(pairs_pred)
    amount = overlap(prior_polygons[a], pred_polygons[b]) if len(a) else np.zeros(0)
    keep = amount >= config.assoc_overlap
    a, b, v = a[keep], b[keep], amount[keep]
    order = np.lexsort((-v, a))  # per prior piece, its largest overlap first
    a, b = a[order], b[order]
    first = np.concatenate([np.ones(min(len(a), 1), bool), a[1:] != a[:-1]])
    matched = np.full(len(prior), -1, np.int64)
    matched[a[first]] = b[first]
    return matched


def _retyped_sides(
    stale_types: tuple[int, int], pred: FrameElements, flagging: NDArray[np.int64]
) -> tuple[int, tuple[int, int]]:
    """Which boundaries a marking change concerns (`LEFT_SIDE` | `RIGHT_SIDE` bits) and the element's new
    `(left, right)` types: per side, the type most of the `flagging` predictions give it (ties: the stale type), a
    side changed where that differs from the stale type. 0 when the flagging predictions keep both types."""
    sides, new = 0, list(stale_types)
    for side, (bit, predicted) in enumerate(zip(SIDE_BITS, (pred.left_type, pred.right_type), strict=True)):
        votes = np.bincount(predicted[flagging].astype(np.int64), minlength=len(BOUNDARY_TYPES)).astype(np.float64)
        votes[stale_types[side]] += 0.5  # a tie keeps the stale type
        winner = int(np.argmax(votes))
        if winner != stale_types[side]:
            sides, new[side] = sides | bit, winner
    return sides, (new[0], new[1])


def _crossing_from_views(pieces: NDArray[np.float64], largest: int, cut: NDArray[np.bool_]) -> NDArray[np.float64]:
    """`(3, P, 3)` polylines of a crossing detected in `(M, 3, P, 3)` pieces (city frame), robust to the noise of
    single detections. Each edge is a straight segment (as AV2 draws a crossing's edges) along the principal axis
    of its pieces' points, each piece's taken about its own mean, at their median offset from it, with a line
    fitted to its heights, from the median of its pieces' starts to the median of their ends along it. A piece's
    start (end) counts only where it is not `cut` `(M, 3, P)` (the point lies at its frame's field-of-view edge);
    where every piece is cut there, the farthest one counts, so that pieces seen in different frames add up to the
    crossing.
    The sides and the sense follow the largest piece: a piece whose left-to-right direction runs against its own is
    turned round, and a piece whose edges run closer to perpendicular to the largest one's (its edges drawn along
    the road) is left out."""
    rep = pieces[largest]
    reference = rep[1, -1, :2] - rep[1, 0, :2]
    reference /= max(float(np.linalg.norm(reference)), 1e-9)
    run = pieces[:, 1, -1, :2] - pieces[:, 1, 0, :2]
    aligned = np.abs(run @ reference) >= np.cos(np.radians(PARALLEL_MAX_ANGLE_DEG)) * np.linalg.norm(run, axis=1)
    aligned[largest] = True
    pieces, cut = pieces[aligned], cut[aligned]
    # Per piece, whether its sides are swapped: its left-to-right direction runs against the largest piece's. (Which
    # of the largest piece's edges is nearer does not tell: a piece placed over half a width along the road from it
    # has its left edge nearer the other one, and both fused edges would then fall in the middle.)
    across = pieces[:, 2, :, :2].mean(axis=1) - pieces[:, 1, :, :2].mean(axis=1)  # (M, 2)
    swapped = across @ (rep[2, :, :2].mean(axis=0) - rep[1, :, :2].mean(axis=0)) < 0
    order = np.where(swapped[:, None], [2, 1], [1, 2])  # (M, 2): each piece's left and right edge
    rows = np.arange(len(pieces))
    sides = [(pieces[rows, order[:, k]], cut[rows, order[:, k]]) for k in (0, 1)]  # (M, P, 3), (M, P) each
    edges = []
    for points, points_cut in sides:
        # The edge's direction: the principal axis of its pieces' points, each piece's about its own mean (so that
        # pieces placed apart do not tilt it); its origin the mean of them all.
        along = (points[..., :2] - points[..., :2].mean(axis=1, keepdims=True)).reshape(-1, 2)
        direction = np.linalg.svd(along, full_matrices=False)[2][0]
        if direction @ reference < 0:
            direction = -direction  # the largest piece's sense
        normal = np.array([-direction[1], direction[0]])
        origin = points[..., :2].reshape(-1, 2).mean(axis=0)
        t = (points[..., :2] - origin) @ direction  # (M, P)
        first, last = np.argmin(t, axis=1), np.argmax(t, axis=1)
        whole_start, whole_end = ~points_cut[rows, first], ~points_cut[rows, last]
        t0 = float(np.median(t[rows, first][whole_start])) if whole_start.any() else float(t.min())
        t1 = float(np.median(t[rows, last][whole_end])) if whole_end.any() else float(t.max())
        offset = float(np.median((points[..., :2] - origin) @ normal))
        z = points[..., 2].reshape(-1)
        slope = np.polyfit(t.reshape(-1), z, 1)[0] if np.ptp(t) > 1e-6 else 0.0  # the edge's height, least squares
        share = np.linspace(t0, t1, pieces.shape[2])
        line = origin + share[:, None] * direction + offset * normal
        height = np.median(z - slope * t.reshape(-1)) + slope * share
        edges.append(np.concatenate([line, height[:, None]], axis=1))
    left, right = edges
    return np.stack([(left + right) / 2, left, right])


def _decide(change: FusedChange, config: FusionConfig) -> None:
    votes = np.array([v for _, v in change.votes])
    weights = np.asarray(change.weights) if change.weights else np.ones(len(votes))
    total = float(weights.sum())
    change.confidence = float(weights @ votes) / total if total > 0 else 0.0
    change.accepted = change.frames_seen >= config.min_frames and change.confidence >= config.min_confidence
