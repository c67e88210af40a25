"""Training samples from a `PAIRS` folder: prior, target (with change labels and topology) and camera images.

All map data of the chosen logs is read once into flat arrays, so a sample is a few slices (map-only loading is
never the bottleneck). Images are decoded with torchvision (`decode_jpeg`), resized to the model's `image_size`
with K scaled to match (`K' = diag(W'/w, H'/h, 1) · K`), and normalised with the ImageNet mean and std. Image paths
are relative to the image root, by default the root the pairs' prepared dataset was converted from.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor
from torch.utils.data import Dataset
from torchvision.io import decode_jpeg, read_file

from exelmap.data import schema
from exelmap.data.change import Change
from exelmap.data.dataset import PairsDataset
from exelmap.data.elements import PED_CROSSING, MapElements
from exelmap.data.fov import crop_to_fov
from exelmap.data.predictions import FrameElements, element_ids, frame_elements_from_lists
from exelmap.errors import DataError, UsageError
from exelmap.model.augment import FlipGroup, FrameMaps, augment_frame
from exelmap.model.config import ModelConfig
from exelmap.model.geometry import bev_cell_coverage, bev_cell_elements, perspective_targets
from exelmap.model.losses import Target
from exelmap.model.network import ModelInputs
from exelmap.synth.changes import log_rng, polygon_crossing
from exelmap.synth.marking import painted_lines, shared_copies
from exelmap.synth.propose import place_crossings

# torchvision 0.29 flags its JPEG decoder as deprecated in favour of torchcodec; it is what this loader uses.
warnings.filterwarnings(
    "ignore", message="The image decoding and encoding capabilities of TorchVision", category=DeprecationWarning
)

FAKES_PER_LOG = 12
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def nearest_prior(points: NDArray[np.float64], cap: int) -> NDArray[np.int64]:
    """Indices, in their order, of the `cap` elements of `points` `(M, 3, P, 3)` (ego frame) whose centerline
    comes nearest to the ego: the prior elements the network sees (all of them when there are no more)."""
    if len(points) <= cap:
        return np.arange(len(points))
    dist = np.linalg.norm(points[:, 0, :, :2], axis=-1).min(-1)
    return np.sort(np.argsort(dist, kind="stable")[:cap])


@dataclass
class Sample:
    """One frame for the network (tensors unbatched)."""

    key: tuple[str, int]
    images: Tensor | None  # (N, 3, H, W) or None without images
    K: Tensor  # (N, 3, 3)
    ego_SE3_cam: Tensor  # (N, 4, 4)
    prior_points: Tensor  # (M, 3, P, 3)
    prior_types: Tensor  # (M, 2)
    prior_kind: Tensor  # (M,)
    target: Target


class FrameDataset(Dataset):
    """The frames of a `PAIRS` folder as network samples.

    Args:
        pairs: the folder.
        config: the model config (image size, number of points, prior cap, field of view).
        image_root: folder the cameras' `image_path`s are relative to; default: each log's `prepare --root`.
        logs: only these logs (default all).
        load_images: decode camera images (False: map-only samples, e.g. for benchmarks; never for a model
            config without images, the no-image control).
        skip_missing: drop frames whose images are missing, and those of logs without images (both counted in
            `skipped`), instead of raising.
        augment: `(drop, fake, undo, flip)` chances of online prior changes (`exelmap.model.augment`), for training
            only; the draws come from `(seed, epoch, frame)`, with `epoch` set by the training loop.
        seed: seed of the online prior changes and of the fake candidates (`FAKES_PER_LOG` per log).
        images_from: "frame", or "other_log": each frame gets the cameras (images, K, poses) of the frame at the
            same place in the next log of another drive (a control: a model that uses the images it is given
            loses what it learnt from them; logs driven along the same poses, such as the demo's unchanged
            twins, are passed over).
    """

    def __init__(
        self,
        pairs: Path,
        config: ModelConfig,
        image_root: Path | None = None,
        logs: list[str] | None = None,
        load_images: bool = True,
        skip_missing: bool = False,
        augment: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        seed: int = 0,
        images_from: str = "frame",
    ) -> None:
        if images_from not in ("frame", "other_log"):
            raise UsageError(f"--images-from must be frame or other-log, got {images_from.replace('_', '-')!r}")
        load_images = load_images and config.images
        self.config = config
        self.augment, self.seed, self.epoch = augment, seed, 0
        self.pairs = PairsDataset(pairs)
        if self.pairs.num_points != config.num_points:
            raise UsageError(
                f"{pairs}: polylines of {self.pairs.num_points} points, the model expects {config.num_points}"
            )
        if not np.allclose(self.pairs.fov, (config.fov_x, config.fov_y), rtol=0, atol=1e-6):
            fx, fy = self.pairs.fov
            raise UsageError(
                f"{pairs}: frames cropped to ±{fx:g} × ±{fy:g} m (prepare_config fov_x / fov_y), the model's field "
                f"of view is ±{config.fov_x:g} × ±{config.fov_y:g} m: train with --set fov_x={fx:g} --set fov_y={fy:g}"
            )
        self.load_images = load_images
        data = self.pairs.data() if image_root is None and load_images else None
        keys, cameras, priors, prior_ids, targets, topologies = [], [], [], [], [], []
        poses: dict[str, NDArray[np.float64]] = {}  # per log: `(F, 4, 4)` city_SE3_ego of its frames
        self.image_roots: list[Path] = []  # per frame: the folder its image paths are relative to
        for log_id in logs or self.pairs.log_ids():
            columns = ["log_id", "timestamp_ns", "city_SE3_ego", "cameras", "prior", "target"]
            table = self.pairs.frames(log_id, columns)
            poses[log_id] = table["city_SE3_ego"].combine_chunks().flatten().to_numpy().reshape(-1, 4, 4)
            where = str(self.pairs.path / "frames" / f"{log_id}.parquet")
            keys += list(zip(table["log_id"].to_pylist(), table["timestamp_ns"].to_pylist(), strict=True))
            cameras += table["cameras"].to_pylist()
            root = Path(image_root) if image_root is not None else data.log_root(log_id) if data else Path()
            self.image_roots += [root] * table.num_rows
            priors.append(frame_elements_from_lists(table["prior"], config.num_points, where, truth=True))
            prior_ids.append(element_ids(table["prior"], where))
            target = frame_elements_from_lists(table["target"], config.num_points, where, truth=True)
            targets.append(target)
            successors = dict(
                zip(
                    *(self.pairs.map_table(log_id)[c].to_pylist() for c in ("element_id", "successors")),
                    strict=True,
                )
            )
            topologies.append((target, element_ids(table["target"], where), successors))
        self.keys, self.cameras = keys, cameras
        self.prior = FrameElements.concatenate_frames(priors)
        self.prior_ids = np.concatenate(prior_ids) if prior_ids else np.zeros(0, np.int64)
        self.target = FrameElements.concatenate_frames(targets)
        self.target_ids = np.concatenate([t[1] for t in topologies]) if topologies else np.zeros(0, np.int64)
        self.successors: list[dict[int, list[int]]] = []
        for t, _, successors in topologies:
            self.successors += [successors] * t.num_frames
        self.change = self.target.change
        self.fakes = self._fake_candidates(poses) if augment[1] > 0 else None
        self.lines = {log_id: self._flip_lines(log_id) for log_id in poses} if augment[3] > 0 else {}
        self.skipped = 0
        self.skipped_logs: list[str] = []
        self.image_frame = np.arange(len(keys))  # frame whose cameras frame f is given
        if load_images:
            self._check_images(skip_missing)
            if images_from == "other_log":
                self.image_frame = self._other_log_frames(poses)

    def _fake_candidates(self, poses: dict[str, NDArray[np.float64]]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Per frame, the fake crossings the online changes may add: `(F + 1,)` offsets into `(K, 3, P, 3)`
        ego-frame points. Placed per log by the proposals' rule, clear of the crossings of the stale map and of
        the map the pairs were made from, and cropped to every frame's field of view as `prepare` crops."""
        cfg = self.config
        prepared = self.pairs.data()
        counts, points = [], []
        for log_id, city_SE3_ego in poses.items():
            stale = schema.map_elements_from_table(self.pairs.map_table(log_id))
            current = prepared.map_elements(log_id)
            extra = (current.kind == PED_CROSSING) & ~np.isin(current.element_id, stale.element_id)
            known = MapElements.concatenate([stale, current.take(np.nonzero(extra)[0])])
            rng = log_rng(self.seed, log_id)
            placed = place_crossings(known, city_SE3_ego, prepared.config, FAKES_PER_LOG, rng, log_id)
            if not placed:
                counts.append(np.zeros(len(city_SE3_ego), np.int64))
                continue
            fakes = MapElements.concatenate([polygon_crossing(p.corners, k) for k, p in enumerate(placed)])
            fov = (cfg.fov_x, cfg.fov_y, cfg.num_points, prepared.config.min_piece_length)
            crops = crop_to_fov(fakes, city_SE3_ego, *fov)
            counts.append(np.diff(crops.frame_offsets))
            points.append(np.stack([crops.centerline, crops.left, crops.right], axis=1))
        offsets = np.concatenate([[0], np.cumsum(np.concatenate(counts))]).astype(np.int64)
        return offsets, np.concatenate(points) if points else np.zeros((0, 3, cfg.num_points, 3))

    def _flip_lines(self, log_id: str) -> list[FlipGroup]:
        """The painted lines of the log's stale map that online changes may flip, each with its copies
        (`exelmap.synth.marking.painted_lines`), as element ids and sides."""
        stale = self.pairs.map_elements(log_id)
        lines = [np.asarray(line, np.int64).T for line in painted_lines(stale, shared_copies(stale))]
        return [(stale.element_id[index], sides) for index, sides in lines]

    def notes(self) -> list[str]:
        """What the loader leaves out, one warning line each: frames skipped, prior elements beyond the cap."""
        lines = []
        if self.skipped:
            lines.append(
                f"{self.skipped} frames skipped (missing images"
                + (f"; {len(self.skipped_logs)} logs without camera images" if self.skipped_logs else "")
                + ")"
            )
        sizes = np.diff(self.prior.frame_offsets)
        if len(self.keys) and self.load_images:
            sizes = sizes[self.index]
        over = sizes > self.config.max_prior_elements
        if over.any():
            lines.append(
                f"{int(over.sum())} of {len(sizes)} frames have more than max_prior_elements = "
                f"{self.config.max_prior_elements} prior elements (up to {int(sizes.max())}): the network sees the "
                f"nearest; {int((sizes[over] - self.config.max_prior_elements).sum())} farther ones are passed "
                "through unjudged (no change flagged); raise max_prior_elements (--set) to judge them"
            )
        return lines

    def left_out_prior(self, items: list[int]) -> FrameElements:
        """The stale prior elements of dataset items `items` that the `max_prior_elements` cap keeps from the
        network (the farthest from the ego), one frame per item: a prediction passes them through, so that no
        element of the map is lost unseen. Without online prior changes only (prediction, validation)."""
        if any(c > 0 for c in self.augment):
            raise ValueError("left_out_prior is for prediction: the dataset augments its priors")
        index, counts = [], []
        for i in items:
            f = self.frame(i)
            a, b = self.prior.frame_offsets[f], self.prior.frame_offsets[f + 1]
            out = np.ones(b - a, dtype=bool)
            out[nearest_prior(self.prior.points[a:b], self.config.max_prior_elements)] = False
            index.append(a + np.nonzero(out)[0])
            counts.append(int(out.sum()))
        return self.prior.take(np.concatenate([np.zeros(0, np.int64), *index]), np.asarray(counts, np.int64))

    def _check_images(self, skip_missing: bool) -> None:
        keep = []
        imageless: dict[str, int] = {}
        for i, cams in enumerate(self.cameras):
            paths = [c["image_path"] for c in cams]
            if not cams or any(p is None for p in paths):
                imageless[self.keys[i][0]] = imageless.get(self.keys[i][0], 0) + 1
                continue
            missing = next((p for p in paths if not (self.image_roots[i] / p).is_file()), None)
            if missing is not None:
                if not skip_missing:
                    raise DataError(
                        "missing camera image (--skip-missing drops such frames)",
                        log_id=self.keys[i][0],
                        path=self.image_roots[i] / missing,
                    )
                self.skipped += 1
                continue
            keep.append(i)
        if imageless and not skip_missing:
            first = next(iter(imageless))
            raise DataError(
                f"{len(imageless)} log(s) without camera images (map only), e.g. this one: the network needs images; "
                "use AV2 sensor or TbV logs with sensors/cameras/ (--skip-missing skips such logs)",
                log_id=first,
                path=self.pairs.path,
            )
        self.skipped += sum(imageless.values())
        self.skipped_logs = sorted(imageless)
        self.index = np.asarray(keep, dtype=np.int64)

    def _other_log_frames(self, poses: dict[str, NDArray[np.float64]]) -> NDArray[np.int64]:
        """Per frame, the frame with images at the same place (clipped) in the next log of the loaded frames
        that is not driven along the same poses."""
        image_frame = np.arange(len(self.keys))
        logs = [k[0] for k in self.keys]
        by_log: dict[str, list[int]] = {}
        for f in self.index.tolist():
            by_log.setdefault(logs[f], []).append(f)
        names = list(by_log)
        for i, name in enumerate(names):
            later = (names[(i + k) % len(names)] for k in range(1, len(names)))
            other = next((n for n in later if not _same_drive(poses[name], poses[n])), None)
            if other is None:
                raise UsageError("images from another log need two logs with images from different drives")
            for j, f in enumerate(by_log[name]):
                image_frame[f] = by_log[other][min(j, len(by_log[other]) - 1)]
        return image_frame

    def __len__(self) -> int:
        return len(self.index) if self.load_images else len(self.keys)

    def frame(self, i: int) -> int:
        return int(self.index[i]) if self.load_images else i

    def maps(self, f: int) -> FrameMaps:
        """Frame `f`'s prior and target, with the online prior changes of the current epoch when augmenting."""
        pa_, pb = self.prior.frame_offsets[f], self.prior.frame_offsets[f + 1]
        ta, tb = self.target.frame_offsets[f], self.target.frame_offsets[f + 1]
        maps = FrameMaps(
            prior_points=self.prior.points[pa_:pb],
            prior_types=np.stack([self.prior.left_type[pa_:pb], self.prior.right_type[pa_:pb]], -1).astype(np.int64),
            prior_kind=self.prior.kind[pa_:pb],
            prior_ids=self.prior_ids[pa_:pb],
            target_points=self.target.points[ta:tb],
            target_types=np.stack([self.target.left_type[ta:tb], self.target.right_type[ta:tb]], -1).astype(np.int64),
            target_kind=self.target.kind[ta:tb],
            target_change=self.change[ta:tb].astype(np.int64),
            target_ids=self.target_ids[ta:tb],
        )
        if not any(c > 0 for c in self.augment):
            return maps
        rng = np.random.default_rng([self.seed, self.epoch, f])
        fakes = (
            self.fakes[1][self.fakes[0][f] : self.fakes[0][f + 1]]
            if self.fakes
            else np.zeros((0, 3, self.config.num_points, 3))
        )
        drop, fake, undo, flip = self.augment
        return augment_frame(maps, drop, fake, undo, flip, fakes, self.lines.get(self.keys[f][0], []), rng)

    def __getitem__(self, i: int) -> Sample:
        f = self.frame(i)
        cfg = self.config
        maps = self.maps(f)
        prior_points, prior_types, prior_kind = maps.prior_points, maps.prior_types, maps.prior_kind
        near = nearest_prior(prior_points, cfg.max_prior_elements)
        prior_points, prior_types, prior_kind = prior_points[near], prior_types[near], prior_kind[near]
        painted = maps.target_change != Change.DELETED  # the current map: what the cameras see
        ids = maps.target_ids
        successors = self.successors[f]
        topology = np.zeros((len(ids), len(ids)), np.float32)
        position = {int(e): k for k, e in enumerate(ids) if e >= 0}
        for a, e in enumerate(ids.tolist()):
            for s in successors.get(e, ()):
                if s in position:
                    topology[a, position[s]] = 1
        cells = cell_elements = None
        if cfg.selected_queries:
            covering = bev_cell_elements(maps.target_points[painted], maps.target_kind[painted], cfg)
            index = np.nonzero(painted)[0]  # painted element → its index in the target
            cells = torch.from_numpy((covering >= 0).astype(np.float32))
            cell_elements = torch.from_numpy(np.where(covering >= 0, index[covering.clip(0)] if len(index) else 0, -1))
        target = Target(
            points=torch.from_numpy(maps.target_points.astype(np.float32)),
            kind=torch.from_numpy(maps.target_kind.astype(np.int64)),
            types=torch.from_numpy(maps.target_types),
            change=torch.from_numpy(maps.target_change),
            topology=torch.from_numpy(topology),
            cells=cells,
            cell_elements=cell_elements,
            coverage=torch.from_numpy(bev_cell_coverage(maps.target_points, cfg)) if cfg.w_mask else None,
        )
        source = int(self.image_frame[f])
        cams = self.cameras[source]
        K = np.asarray([c["K"] for c in cams], np.float32).reshape(-1, 3, 3)
        pose = np.asarray([c["ego_SE3_cam"] for c in cams], np.float32).reshape(-1, 4, 4)
        images = None
        if self.load_images:
            h, w = cfg.image_size
            imgs = []
            for k, c in enumerate(cams):
                img = _read_image(self.image_roots[source] / c["image_path"], self.keys[source][0])
                # K is for the calibrated image size; the image is resized to the model's size.
                scale = np.array([[w / c["width"], 0, 0], [0, h / c["height"], 0], [0, 0, 1]], np.float32)
                K[k] = scale @ K[k]
                imgs.append(_resize_normalise(img, (h, w)))
            images = torch.stack(imgs)
            if cfg.w_perspective and source == f:  # another log's cameras do not see this frame's map
                masks, valid = perspective_targets(maps.target_points[painted], maps.target_kind[painted], K, pose, cfg)
                target.perspective, target.perspective_valid = torch.from_numpy(masks), torch.from_numpy(valid)
        return Sample(
            self.keys[f],
            images,
            torch.from_numpy(K),
            torch.from_numpy(pose),
            torch.from_numpy(prior_points.astype(np.float32)),
            torch.from_numpy(prior_types.astype(np.int64)),
            torch.from_numpy(prior_kind.astype(np.int64)),
            target,
        )


def _read_image(path: Path, log_id: str) -> Tensor:
    try:
        return decode_jpeg(read_file(str(path)))
    except (RuntimeError, OSError) as e:
        raise DataError(f"cannot decode image: {str(e).splitlines()[0]}", log_id=log_id, path=path) from None


def _resize_normalise(img: Tensor, size: tuple[int, int]) -> Tensor:
    x = F.interpolate(img[None].float() / 255.0, size=size, mode="bilinear", antialias=True, align_corners=False)[0]
    mean = torch.tensor(IMAGENET_MEAN)[:, None, None]
    std = torch.tensor(IMAGENET_STD)[:, None, None]
    return (x - mean) / std


def collate(samples: list[Sample]) -> tuple[ModelInputs, list[Target], list[tuple[str, int]]]:
    """Batch samples: priors padded to the largest with a mask, cameras padded (absent ones masked)."""
    b = len(samples)
    n = max(len(s.K) for s in samples)
    m = max(len(s.prior_points) for s in samples)
    p = samples[0].prior_points.shape[2] if m else (samples[0].target.points.shape[2] if samples else 10)
    K = torch.eye(3).repeat(b, n, 1, 1)
    pose = torch.eye(4).repeat(b, n, 1, 1)
    cam_mask = torch.zeros(b, n, dtype=torch.bool)
    prior_points = torch.zeros(b, m, 3, p, 3)
    prior_types = torch.zeros(b, m, 2, dtype=torch.long)
    prior_mask = torch.zeros(b, m, dtype=torch.bool)
    prior_kind = torch.zeros(b, m, dtype=torch.long)
    images = None
    if samples and samples[0].images is not None:
        images = torch.zeros(b, n, *samples[0].images.shape[1:])
    for i, s in enumerate(samples):
        k = len(s.K)
        K[i, :k], pose[i, :k], cam_mask[i, :k] = s.K, s.ego_SE3_cam, True
        if images is not None:
            images[i, :k] = s.images
        j = len(s.prior_points)
        prior_points[i, :j], prior_types[i, :j], prior_mask[i, :j] = s.prior_points, s.prior_types, True
        prior_kind[i, :j] = s.prior_kind
    if images is None:
        images = torch.zeros(b, n, 3, 1, 1)
    inputs = ModelInputs(images, K, pose, cam_mask, prior_points, prior_types, prior_mask, prior_kind)
    return inputs, [s.target for s in samples], [s.key for s in samples]


def _same_drive(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Whether two logs' `(F, 4, 4)` city_SE3_ego frame poses trace the same drive (every position within 1 m)."""
    return a.shape == b.shape and bool(np.allclose(a[:, :3, 3], b[:, :3, 3], rtol=0.0, atol=1.0))
