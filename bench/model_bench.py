"""Benchmark the ExelMap network: forward + backward time and peak memory per sample.

On CPU for the `tiny` and `paper` presets (7 cameras, 30 prior elements, 20 targets); with a CUDA GPU also `paper`
in bf16 autocast at batch 1 and 4 (samples/s and peak GPU memory). Each configuration runs in its own process so
that the peak resident memory is its own.

    python bench/model_bench.py [--repeats 3] [--paper-image 768 1024]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from dataclasses import replace
from datetime import date

import torch
from common import cpu_name, isolated  # bench/common.py (the script's folder is on sys.path)


def run(preset: str, image: tuple[int, int] | None, batch: int, device: str, bf16: bool, repeats: int) -> dict:
    from exelmap.model.config import PRESETS
    from exelmap.model.losses import Target, total_loss
    from exelmap.model.network import ModelInputs, build_model

    torch.manual_seed(0)
    cfg = PRESETS[preset] if image is None else replace(PRESETS[preset], image_size=tuple(image))
    model = build_model(cfg).to(device).train()
    h, w = cfg.image_size
    K = torch.tensor([[w * 0.8, 0, w / 2], [0, w * 0.8, h / 2], [0, 0, 1.0]]).expand(batch, 7, 3, 3).clone()
    poses = torch.eye(4).expand(batch, 7, 4, 4).clone()
    for i in range(7):
        yaw = torch.tensor(2 * torch.pi * i / 7)
        rz = torch.tensor([[yaw.cos(), -yaw.sin(), 0], [yaw.sin(), yaw.cos(), 0], [0, 0, 1.0]])
        poses[:, i, :3, :3] = rz @ torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        poses[:, i, 2, 3] = 1.6
    m = 30
    x = ModelInputs(
        torch.randn(batch, 7, 3, h, w),
        K,
        poses,
        torch.ones(batch, 7, dtype=torch.bool),
        torch.randn(batch, m, 3, cfg.num_points, 3) * 10,
        torch.randint(0, 3, (batch, m, 2)),
        torch.ones(batch, m, dtype=torch.bool),
        torch.randint(0, 2, (batch, m)),
    ).to(device)
    targets = [
        Target(
            torch.randn(20, 3, cfg.num_points, 3, device=device) * 10,
            torch.randint(0, 2, (20,), device=device),
            torch.randint(0, 3, (20, 2), device=device),
            torch.randint(0, 3, (20,), device=device),
            torch.zeros(20, 20, device=device),
        )
        for _ in range(batch)
    ]
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    times = []
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for _ in range(repeats + 1):
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        with torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=bf16):
            outputs = model(x)
            loss, _ = total_loss(outputs, targets, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    step = sorted(times[1:])[len(times[1:]) // 2]
    out = {
        "preset": preset,
        "image": list(cfg.image_size),
        "batch": batch,
        "device": device,
        "bf16": bf16,
        "seconds_per_step": step,
        "samples_per_s": batch / step,
        "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
        "peak_rss_GiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    if device == "cuda":
        out["peak_gpu_GiB"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--paper-image", type=int, nargs=2, default=(768, 1024))
    args = parser.parse_args()
    print(
        f"# model benchmark, {date.today()}, {cpu_name()}, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    runs = [
        ("tiny", None, 1, "cpu", False),
        ("tiny", None, 4, "cpu", False),
        ("paper", tuple(args.paper_image), 1, "cpu", False),
    ]
    if torch.cuda.is_available():
        runs += [("paper", tuple(args.paper_image), b, "cuda", True) for b in (1, 4)]
    for preset, image, batch, device, bf16 in runs:
        print(json.dumps(isolated(run, preset, image, batch, device, bf16, args.repeats)))


if __name__ == "__main__":
    main()
