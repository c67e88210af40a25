"""No shortcut in the data: a fake crossing cannot be told from a real one by the stale map alone.

The demo world's crossings, the proposals accepted as manual insertions (fakes in the stale map, labelled
deleted) and the test logs' real changes must come from one distribution, or a model learns to spot fakes by their
geometry instead of looking for paint in the images. Two classifiers that see only the stale map (gradient boosting
and logistic regression on each crossing's geometry and its place among the lanes and the drive) are trained and
scored on held-out logs: both must stay at chance (balanced accuracy <= 0.60). A power check feeds the same test
fakes widened by 0.5 m, a shortcut smaller than the one the world had before (fakes spanning exactly the lanes,
real crossings overhanging them by up to 0.5 m, placed elsewhere and wider): it must be found.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from exelmap.data import schema
from exelmap.data.dataset import PairsDataset
from exelmap.data.elements import LANE, PED_CROSSING
from exelmap.world.demo import run_demo

sklearn = pytest.importorskip("sklearn")
from sklearn.ensemble import HistGradientBoostingClassifier  # noqa: E402
from sklearn.linear_model import LogisticRegression  # noqa: E402
from sklearn.metrics import balanced_accuracy_score  # noqa: E402
from sklearn.model_selection import GroupKFold  # noqa: E402
from sklearn.pipeline import make_pipeline  # noqa: E402
from sklearn.preprocessing import StandardScaler  # noqa: E402

FEATURES = (
    "width",
    "span",
    "outside_lanes",
    "lanes_crossed",
    "to_intersection",
    "axis_vs_lane",
    "to_other_crossing",
    "to_drive",
    "height_vs_lane",
)


def crossing_features(pairs: Path, widen_fakes_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per crossing of every stale map: `(N, len(FEATURES))` features, `(N,)` fake (deleted) or real, `(N,)` log."""
    dataset = PairsDataset(pairs)
    changes = dataset.changes().to_pydict()
    fake_ids = {
        (log, e)
        for log, e, t in zip(changes["log_id"], changes["element_id"], changes["type"], strict=True)
        if t == "deletion"
    }
    rows, labels, groups = [], [], []
    for g, log_id in enumerate(dataset.log_ids()):
        stale = schema.map_elements_from_table(dataset.map_table(log_id))
        poses = dataset.frames(log_id, ["city_SE3_ego"])["city_SE3_ego"].combine_chunks()
        drive = shapely.LineString(poses.flatten().to_numpy().reshape(-1, 4, 4)[:, :2, 3])
        lanes = np.nonzero((stale.kind == LANE) & ~stale.is_intersection)[0]
        junctions = np.nonzero(stale.is_intersection)[0]
        crossings = np.nonzero(stale.kind == PED_CROSSING)[0]
        polygons = np.asarray(stale.polygons(), dtype=object)
        road = shapely.union_all(shapely.make_valid(polygons[lanes]))
        junction = shapely.union_all(shapely.make_valid(polygons[junctions]))
        lane_tree = shapely.STRtree(polygons[lanes])
        for i in crossings:
            a, b = (
                stale.left[stale.offsets[i] : stale.offsets[i + 1]],
                stale.right[stale.offsets[i] : stale.offsets[i + 1]],
            )
            fake = (log_id, int(stale.element_id[i])) in fake_ids
            polygon = polygons[i]
            if fake and widen_fakes_m:
                polygon = shapely.buffer(polygon, widen_fakes_m / 2, join_style="mitre")
            edge = a[-1, :2] - a[0, :2]
            span = float(np.linalg.norm(edge))
            width = float(polygon.area / max(span, 1e-6))
            nearest = lanes[lane_tree.nearest(shapely.centroid(polygon))]
            centre = stale.left[stale.offsets[nearest] : stale.offsets[nearest + 1], :2]
            direction = centre[-1] - centre[0]
            cos = abs(float(edge @ direction)) / max(span * float(np.linalg.norm(direction)), 1e-6)
            others = [polygons[j] for j in crossings if j != i]
            lane_z = stale.left[stale.offsets[nearest] : stale.offsets[nearest + 1], 2].mean()
            rows.append(
                [
                    width,
                    span,
                    float(shapely.area(shapely.difference(polygon, road)) / max(polygon.area, 1e-6)),
                    float(len(lane_tree.query(polygon, predicate="intersects"))),
                    float(shapely.distance(polygon, junction)) if not junction.is_empty else 100.0,
                    cos,
                    float(min(shapely.distance(polygon, others))) if others else 100.0,
                    float(shapely.distance(shapely.centroid(polygon), drive)),
                    float(np.concatenate([a, b])[:, 2].mean() - lane_z),
                ]
            )
            labels.append(fake)
            groups.append(g)
    return np.asarray(rows), np.asarray(labels), np.asarray(groups)


def held_out_balanced_accuracy(x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> dict[str, float]:
    """Balanced accuracy of each prior-only classifier on held-out logs (5-fold, grouped by log)."""
    models = {
        "gradient boosting": lambda: HistGradientBoostingClassifier(max_iter=200, class_weight="balanced"),
        "logistic regression": lambda: make_pipeline(StandardScaler(), LogisticRegression(class_weight="balanced")),
    }
    out = {}
    for name, make in models.items():
        predicted = np.zeros_like(y)
        for train, test in GroupKFold(n_splits=5).split(x, y, groups):
            predicted[test] = make().fit(x[train], y[train]).predict(x[test])
        out[name] = float(balanced_accuracy_score(y, predicted))
    return out


@pytest.fixture(scope="module")
def demo_pairs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("shortcut")
    run_demo(out, logs=96, seed=11, changes_per_log=2, no_train=True, images=False, progress=False)
    return [out / "pairs" / split for split in ("train", "val", "test")]


def _pooled(pairs: list[Path], widen_fakes_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    parts = [crossing_features(p, widen_fakes_m) for p in pairs]
    offsets = np.cumsum([0] + [int(p[2].max()) + 1 for p in parts[:-1]])
    return (
        np.concatenate([p[0] for p in parts]),
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] + o for p, o in zip(parts, offsets, strict=True)]),
    )


@pytest.mark.slow
def test_fake_crossings_cannot_be_told_from_real_ones_without_the_images(demo_pairs: list[Path]) -> None:
    x, y, groups = _pooled(demo_pairs)
    assert y.sum() >= 120 and (~y).sum() >= 200, (int(y.sum()), int((~y).sum()))
    scores = held_out_balanced_accuracy(x, y, groups)
    assert max(scores.values()) <= 0.60, scores


@pytest.mark.slow
def test_the_classifiers_find_a_half_metre_shortcut(demo_pairs: list[Path]) -> None:
    x, y, groups = _pooled(demo_pairs, widen_fakes_m=0.5)
    scores = held_out_balanced_accuracy(x, y, groups)
    assert scores["gradient boosting"] > 0.70, scores
