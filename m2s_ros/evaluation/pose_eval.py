"""`m2s-eval pose --data DIR [--checkpoint [METHOD=]PATH ...] [--split test] [--json]`: pose metrics per method.

For each method (ours, mean_max, no_image, no_permutation) with a checkpoint, on the held-out split of the pose
dataset: GD (geodesic rotation error, rad), RMSE (translation, m), CD (Chamfer distance, m^2: squared distances,
mean over points, summed over both directions), PA (share of components with CD < 0.01) and PA_step (share of steps
whose mean component CD < 0.01), per family and `all`, after the best assignment among equivalent components.

Without --checkpoint: the shipped models, `m2s_ros/assets/models/pose_<method>.pt` (at least `pose_ours.pt`); a
method whose checkpoint is absent is left out. A checkpoint's method is its model variant unless given as
METHOD=PATH; any other label (e.g. `ours@30min=runs/train/ours/snapshot_30min.pt`) adds a row. `--json`: the
last line is one JSON object {method: {family: {GD, RMSE, CD, PA, PA_step}}}; training time and steps per method are in the table (and under `"_meta"` with --meta). `GD_sym` (extra): GD up to the PCA
sign flips under which the part's cloud is symmetric (the rotations that give the same shape).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import torch

from m2s_ros.core.model.checkpoint import load_model
from m2s_ros.core.model.data import load_split
from m2s_ros.core.model.evaluate import aggregate, predict_records
from m2s_ros.core.model.inference import DEFAULT_CHECKPOINT

log = logging.getLogger(__name__)

METHODS = ("ours", "mean_max", "no_image", "no_permutation")
METRICS = ("GD", "RMSE", "CD", "PA", "PA_step", "GD_sym")
LABELS = {"ours": "Ours", "mean_max": "Mean-Max Pool", "no_image": "w/o image", "no_permutation": "w/o permutations"}


def shipped_checkpoints(models_dir: Path = DEFAULT_CHECKPOINT.parent) -> dict[str, Path]:
    """{method: path} of the shipped checkpoints that exist."""
    out = {}
    for m in METHODS:
        p = models_dir / f"pose_{m}.pt"
        if p.is_file():
            out[m] = p
    return out


def parse_checkpoints(specs: list[str]) -> dict[str, Path]:
    """[METHOD=]PATH specs -> {method: path}; a bare path takes its model variant as the method."""
    out: dict[str, Path] = {}
    for spec in specs:
        method, sep, path = spec.partition("=")
        if sep and method and "/" not in method:  # a method name or any label, e.g. ours@30min
            if not Path(path).is_file():
                raise FileNotFoundError(f"checkpoint not found: {path}")
            out[method] = Path(path)
            continue
        p = Path(spec)
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint not found: {p}")
        from m2s_ros.core.model.checkpoint import read_checkpoint
        out[read_checkpoint(p)["model_config"]["variant"]] = p
    return out


def evaluate_checkpoints(checkpoints: dict[str, Path], data: str | Path, split: str = "test",
                         max_samples: int | None = None, batch_size: int = 32, progress: bool = True
                         ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(metrics {method: {family: {...}}}, meta {method: {checkpoint, train_time_s, steps, samples_seen,
    eval_s}}). Samples are prepared once per (image size, point count)."""
    cache: dict[tuple[int, int], list] = {}
    results: dict[str, Any] = {}
    meta: dict[str, Any] = {}
    # the paper's methods first, then any other labels in the order given
    for method in [m for m in METHODS if m in checkpoints] + [m for m in checkpoints if m not in METHODS]:
        model, ckpt = load_model(checkpoints[method])
        key = (model.cfg.image_size, model.cfg.n_points)
        if key not in cache:
            # the point subset is seeded per sample (seed 0), the same for every method
            cache[key] = load_split(data, split, key[0], key[1], 0, max_samples, progress=progress)
        t0 = time.perf_counter()
        with torch.no_grad():
            records = predict_records(model, cache[key], batch_size, progress=progress)
        results[method] = aggregate(records)
        m = ckpt.get("meta", {})
        meta[method] = {"checkpoint": str(checkpoints[method]), "train_time_s": m.get("train_time_s"),
                        "steps": m.get("step"), "samples_seen": m.get("samples_seen"),
                        "eval_s": round(time.perf_counter() - t0, 1)}
    return results, meta


def format_table(results: dict[str, Any], meta: dict[str, Any]) -> str:
    """Markdown table: one row per method and family."""
    lines = ["| method | family | steps | components | GD (rad) | GD_sym (rad) | RMSE (m) | CD (m^2) | PA | PA_step "
             "| trained |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for method, fams in results.items():
        mt = meta.get(method, {})
        tt = mt.get("train_time_s")
        trained = f"{tt / 60:.1f} min, {mt.get('samples_seen')} samples" if tt is not None else "?"
        for fam, m in fams.items():
            lines.append(f"| {LABELS.get(method, method)} | {fam} | {m['n_steps']} | {m['n_components']} | "
                         f"{m['GD']:.3f} | {m['GD_sym']:.3f} | {m['RMSE']:.3f} | {m['CD']:.4f} | {m['PA']:.3f} | "
                         f"{m['PA_step']:.3f} | "
                         f"{trained if fam == 'all' else ''} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-eval pose", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="pose dataset folder (with train/ and test/)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="[METHOD=]PATH",
                    help="checkpoint(s) to evaluate; default: the shipped models")
    ap.add_argument("--max-samples", type=int, default=None, help="evaluate only the first N samples")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on 2 shared cores)")
    ap.add_argument("--pictures", default=None, metavar="PNG",
                    help="also draw test steps with target (green) and predicted (red) points of ours (or the first)")
    ap.add_argument("--meta", action="store_true", help="add training time etc. under '_meta' in the JSON")
    ap.add_argument("--json", action="store_true", help="print the metrics as one JSON object on the last line")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    try:
        checkpoints = parse_checkpoints(args.checkpoint) if args.checkpoint else shipped_checkpoints()
    except (FileNotFoundError, ValueError) as e:
        ap.error(str(e))
    if not checkpoints:
        ap.error(f"no checkpoint given and none shipped ({DEFAULT_CHECKPOINT} is absent)")
    if not args.checkpoint and "ours" not in checkpoints:
        log.warning("the shipped model %s is absent", DEFAULT_CHECKPOINT)
    results, meta = evaluate_checkpoints(checkpoints, args.data, args.split, args.max_samples, args.batch_size,
                                         progress=not args.json)
    if args.pictures:
        from m2s_ros.evaluation.pose_pictures import save_prediction_sheet

        method = "ours" if "ours" in checkpoints else next(iter(checkpoints))
        model, _ = load_model(checkpoints[method])
        print(f"pictures of {method}: {save_prediction_sheet(model, args.data, args.pictures, split=args.split)}")
    print(f"pose metrics on {args.data} ({args.split}); PA threshold CD < 0.01 m^2")
    print(format_table(results, meta))
    if args.json:
        out = {m: {f: {k: v[k] for k in METRICS} for f, v in fams.items()} for m, fams in results.items()}
        if args.meta:
            out["_meta"] = meta
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
