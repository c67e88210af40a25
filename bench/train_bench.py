"""Benchmark training: data-loader frames/s (map only, and with 7 JPEGs per frame) and `tiny` samples/s on CPU.

Data: 4 generated logs (AV2 layout) with camera JPEGs of `--image W H` (noise, so decoding is not helped by flat
content), prepared at 2 Hz and synthesised. With a CUDA GPU, `paper` training steps at batch 4 in bf16 too.

    python bench/train_bench.py [--image 1024 775] [--steps 20]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import torch
from common import cpu_name  # bench/common.py (the script's folder is on sys.path)
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from exelmap.data.prepare import prepare
from exelmap.model.config import PRESETS
from exelmap.model.data import FrameDataset, collate
from exelmap.model.train import TrainConfig, train
from exelmap.synth.pairs import synthesize
from exelmap.world.demo import DEMO_MODEL_OVERRIDES, DEMO_TRAINING
from exelmap.world.town import generate_log
from tests.helpers import add_camera_images


def frames_per_s(ds: FrameDataset, workers: int, batch: int = 4) -> float:
    loader = DataLoader(ds, batch_size=batch, collate_fn=collate, num_workers=workers)
    start = time.perf_counter()
    n = sum(len(keys) for _, _, keys in loader)
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--image", type=int, nargs=2, default=(1024, 775))
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    print(f"# train benchmark, {date.today()}, {cpu_name()}, torch {torch.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for seed in range(4):
            add_camera_images(generate_log(root / "logs", seed), rate_hz=2.5, size=tuple(args.image), seed=seed)
        prepare(root / "logs", root / "ds", progress=False)
        synthesize(root / "ds", root / "pairs", progress=False)
        tiny = PRESETS["tiny"]
        maps = FrameDataset(root / "pairs", tiny, load_images=False)
        start = time.perf_counter()
        for i in range(len(maps)):
            maps[i]
        single = len(maps) / (time.perf_counter() - start)
        print(
            f"map-only samples ({len(maps)} frames): {single:.0f} frames/s per core (no collate), "
            f"{frames_per_s(maps, 0):.0f} frames/s through DataLoader + collate, batch 4"
        )
        # The demo's training samples: online prior changes and BEV cell targets (two-stage query selection).
        demo = replace(tiny, **DEMO_MODEL_OVERRIDES)
        online = (DEMO_TRAINING.augment_drop, DEMO_TRAINING.augment_fake, DEMO_TRAINING.augment_undo)
        augmented = FrameDataset(root / "pairs", demo, load_images=False, augment=online)
        start = time.perf_counter()
        for i in range(len(augmented)):
            augmented[i]
        print(
            f"map-only samples with online prior changes {online} and BEV cell targets "
            f"({demo.bev_h}x{demo.bev_w}): {len(augmented) / (time.perf_counter() - start):.0f} frames/s per core"
        )
        with_images = FrameDataset(root / "pairs", tiny)
        for workers in (0, 2):
            print(
                f"with 7 JPEGs of {args.image[0]}x{args.image[1]} resized to {tiny.image_size[1]}x"
                f"{tiny.image_size[0]}: {frames_per_s(with_images, workers):.1f} frames/s, {workers} workers"
            )
        start = time.perf_counter()
        train(root / "pairs", root / "run", tiny, TrainConfig(steps=args.steps, warmup_steps=2), progress=False)
        elapsed = time.perf_counter() - start
        print(
            f"tiny training on CPU, batch 1, images loaded in the loop: {args.steps / elapsed:.1f} samples/s "
            f"({args.steps} steps in {elapsed:.1f} s)"
        )
        if torch.cuda.is_available():
            paper = replace(PRESETS["paper"], image_size=(768, 1024))
            start = time.perf_counter()
            train(
                root / "pairs",
                root / "gpu",
                paper,
                TrainConfig(steps=args.steps, batch_size=4, warmup_steps=2),
                progress=False,
            )
            print(
                f"paper on {torch.cuda.get_device_name()}, bf16, batch 4: "
                f"{4 * args.steps / (time.perf_counter() - start):.2f} samples/s"
            )


if __name__ == "__main__":
    main()
