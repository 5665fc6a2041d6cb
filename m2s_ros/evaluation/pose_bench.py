"""`m2s-bench pose [--checkpoint PATH] [--components 2 4 6] [--repeats N] [--json]`: pose inference latency.

Times `PoseEstimator.estimate` for one step (a 576x576 drawing, which is resized to the model's input, and one
2,000-point cloud per component, canonicalised inside) for each component count, on this CPU; reports median,
90th percentile and mean in milliseconds, and the model-only forward time.
"""
from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from pathlib import Path

import numpy as np
import torch

from m2s_ros.core.model.inference import DEFAULT_CHECKPOINT, PoseEstimator
from m2s_ros.core.model.net import count_parameters


def bench(estimator: PoseEstimator, components: list[int], repeats: int, points: int = 2000, image_size: int = 576,
          seed: int = 0) -> dict[str, dict[str, float]]:
    """{str(C): {median_ms, p90_ms, mean_ms, model_ms}} for each component count C."""
    rng = np.random.default_rng(seed)
    image = np.full((image_size, image_size), 255, np.uint8)
    image[rng.random((image_size, image_size)) < 0.02] = 0
    out = {}
    for C in components:
        clouds = [rng.normal(size=(points, 3)) * rng.uniform(0.02, 0.4, 3) for _ in range(C)]
        equiv = list(range(C))
        estimator.estimate(image, clouds, equiv)  # warm-up
        full, model = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            estimator.estimate(image, clouds, equiv)
            full.append(time.perf_counter() - t0)
            batch, _ = estimator.prepare(image, clouds, equiv)
            t1 = time.perf_counter()
            with torch.no_grad():
                estimator.model(batch["image"], batch["points"], batch["mask"], batch["equiv"])
            model.append(time.perf_counter() - t1)
        a = np.array(full) * 1e3
        out[str(C)] = {"median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2),
                       "mean_ms": round(float(a.mean()), 2),
                       "model_ms": round(float(np.median(np.array(model) * 1e3)), 2)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-bench pose", description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--components", type=int, nargs="+", default=[2, 4, 6])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    est = PoseEstimator.load(Path(args.checkpoint))
    res = bench(est, args.components, args.repeats)
    info = {"checkpoint": args.checkpoint, "variant": est.config.variant, "parameters": count_parameters(est.model),
            "threads": args.threads, "cpu": platform.processor() or platform.machine(), "repeats": args.repeats}
    print(f"pose inference latency ({info['variant']}, {info['parameters']} parameters, {args.threads} thread(s), "
          f"{args.repeats} repeats)")
    print("| components | median (ms) | p90 (ms) | mean (ms) | model forward (ms) |")
    print("|---|---|---|---|---|")
    for C, r in res.items():
        print(f"| {C} | {r['median_ms']:.1f} | {r['p90_ms']:.1f} | {r['mean_ms']:.1f} | {r['model_ms']:.1f} |")
    if args.json:
        print(json.dumps({"latency": res, **info}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
