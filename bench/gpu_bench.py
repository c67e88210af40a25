"""Benchmark the `paper` preset as the paper trains it: bf16 autocast, batch 8, AdamW, one GPU.

Reports the training step time (forward, loss, backward, optimizer; CUDA-synchronised), the peak GPU memory, and
the data loader's throughput against the step rate (is the GPU starved?). Runs on a generated demo world with
rendered camera images (resized to the preset's image size by the loader, as real AV2 images are).

    python bench/gpu_bench.py [--steps 20] [--batch-size 8] [--workers 8]
    python bench/gpu_bench.py --device cpu --steps 2 --batch-size 1 --set image_size=[96,128]   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import torch
from common import cpu_name  # bench/common.py (the script's folder is on sys.path)
from torch.utils.data import DataLoader

from exelmap.model.config import PRESETS, ModelConfig
from exelmap.model.data import FrameDataset, collate
from exelmap.model.losses import total_loss
from exelmap.model.network import build_model, full_precision
from exelmap.world.demo import run_demo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--set", action="append", default=[], help="KEY=VALUE override of the paper preset")
    args = parser.parse_args()
    device = torch.device(args.device)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    if "image_size" in overrides:
        overrides["image_size"] = tuple(overrides["image_size"])
    config = ModelConfig.from_dict({**PRESETS["paper"].to_dict(), **overrides})
    config.validate()
    with tempfile.TemporaryDirectory() as tmp:
        run_demo(Path(tmp) / "demo", logs=3, no_train=True, progress=False)
        dataset = FrameDataset(Path(tmp) / "demo" / "pairs" / "train", config)
        loader = DataLoader(
            dataset, batch_size=args.batch_size, shuffle=True, collate_fn=collate, num_workers=args.workers
        )
        # The loader alone: samples per second it can feed.
        start, seen = time.perf_counter(), 0
        for _, targets, _ in loader:
            seen += len(targets)
            if seen >= args.batch_size * max(4, args.steps // 2):
                break
        loader_rate = seen / (time.perf_counter() - start)

        model = build_model(config).to(device)
        model.train()
        optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-4, weight_decay=0.01)
        autocast = device.type == "cuda"
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        times = []
        batches = iter(loader)
        for step in range(args.steps + 1):  # the first step compiles kernels and fills caches
            try:
                inputs, targets, _ = next(batches)
            except StopIteration:
                batches = iter(loader)
                inputs, targets, _ = next(batches)
            inputs = inputs.to(device)
            targets = [
                replace(t, **{k: v.to(device) for k, v in vars(t).items() if isinstance(v, torch.Tensor)})
                for t in targets
            ]
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=autocast):
                outputs = model(inputs)
            outputs = [full_precision(o) for o in outputs]
            loss, _ = total_loss(outputs, targets, config)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
            optimizer.step()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if step > 0:
                times.append(time.perf_counter() - t0)
        step_s = sorted(times)[len(times) // 2]
        peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
        print(f"# paper preset, {date.today()}, {name}, torch {torch.__version__}, bf16 {autocast}")
        parameters = sum(p.numel() for p in model.parameters()) / 1e6
        print(f"image size {config.image_size}, batch {args.batch_size}, {parameters:.1f} M parameters")
        print(f"step time: median {step_s:.3f} s over {len(times)} steps ({args.batch_size / step_s:.1f} samples/s)")
        print(f"peak GPU memory: {peak:.1f} GiB")
        print(
            f"loader: {loader_rate:.1f} samples/s with {args.workers} workers "
            f"({'enough' if loader_rate >= args.batch_size / step_s else 'the GPU waits for data'})"
        )


if __name__ == "__main__":
    main()
