"""`m2s-eval perception`: identification accuracy and 6D pose error of scene perception on random table layouts.

Each trial lays one demo item's parts out on the table (stable resting poses, no overlaps), renders the cell's
camera (config intrinsics and pose) in PyBullet, adds D435-like depth noise (on by default), and runs the detector
with the item's parts as bodies. A part counts as identified when a detection of its equivalence group lies within
20 mm and 10 degrees (modulo the part's symmetry) of it; equivalent parts are matched to detections by the
Hungarian method. Translation error is that of the part's box centre; rotation error is modulo symmetry.

    python -m m2s_ros.evaluation.perception_eval --trials 10 [--json] [--no-noise] [--oracle]
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

log = logging.getLogger("m2s_ros.evaluation.perception")

ID_TRANS_M = 0.020
ID_ROT_RAD = np.radians(10.0)
TARGET = {"identified": 0.95, "trans_mm": 5.0, "rot_deg": 3.0}


def demo_items() -> list[Any]:
    """The demo furniture: the FLISAT-like stool (with and without stretchers) and generated stools and chairs."""
    from m2s_ros.core.furniture.generator import demo_stool, generate_item

    return [demo_stool(False), demo_stool(True), generate_item("stool", 0), generate_item("chair", 0),
            generate_item("stool", 1), generate_item("chair", 1)]


def _layout(meshes: dict[str, Any], seed: int, keep_out: tuple = ()) -> dict[str, np.ndarray]:
    """Parts lying flat (either side up) at random yaw over the table, clear of the arm bases."""
    from m2s_ros.core.perception.scenes import simple_layout

    return simple_layout({k: np.asarray(m.vertices) for k, m in meshes.items()}, np.random.default_rng(seed),
                         lo=(-0.55, -0.37), hi=(0.55, 0.37), gap=0.015, keep_out=keep_out)


def match_errors(result: Any, bodies: list[Any], truth: dict[str, np.ndarray], groups: dict[str, int]
                 ) -> list[dict[str, Any]]:
    """Per ground-truth part: the matched detection's errors (equivalent parts interchangeable), or None."""
    from m2s_ros.core.perception.models import equivalent_pose, pose_errors

    by_id = {b.id: b for b in bodies}
    dets = [d for d in result.detections if d.body is not None]
    rows = []
    for g in sorted(set(groups.values())):
        gt_ids = [i for i in truth if groups[i] == g]
        ds = [d for d in dets if groups.get(d.body.id) == g]
        err = np.full((len(ds), len(gt_ids), 2), np.inf)
        for a, d in enumerate(ds):
            for c, pid in enumerate(gt_ids):
                # the detected body's pose, read as the pose of an equivalent part: same shape, other mesh frame
                T_est = equivalent_pose(d.T_world_body, d.body, by_id[pid])
                err[a, c] = pose_errors(T_est, truth[pid], by_id[pid])
        matched: dict[str, tuple[float, float]] = {}
        if len(ds) and len(gt_ids):
            cost = err[:, :, 0] + 0.05 * err[:, :, 1]
            r, c = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
            for a, b in zip(r, c):
                matched[gt_ids[b]] = (float(err[a, b, 0]), float(err[a, b, 1]))
        for pid in gt_ids:
            e = matched.get(pid)
            ok = e is not None and e[0] <= ID_TRANS_M and e[1] <= ID_ROT_RAD
            rows.append({"id": pid, "identified": bool(ok), "trans_m": None if e is None else e[0],
                         "rot_rad": None if e is None else e[1]})
    return rows


def run(trials: int, seed: int = 0, noise: bool = True, oracle: bool = False, config: str | None = None,
        only: set[int] | None = None) -> dict[str, Any]:
    """`only`: run just these trial numbers (same layouts and noise as in the full run, for debugging misses)."""
    from m2s_ros.core.cell_config import CellConfig
    from m2s_ros.core.perception.depth_noise import apply_depth_noise
    from m2s_ros.core.perception.identify import Identifier
    from m2s_ros.core.perception.render import SceneRenderer
    from m2s_ros.core.perception.scenes import LayoutError, item_bodies
    from m2s_ros.core.perception.segment import params_for_cell

    cell = CellConfig.load(config)
    seg_params = params_for_cell(cell)
    items = demo_items()
    rows: list[dict[str, Any]] = []
    seconds: list[float] = []
    per_trial = []
    cpu: list[float] = []
    false_pos = 0
    with tempfile.TemporaryDirectory(prefix="m2s_perception_eval_") as tmp, SceneRenderer(cell.camera, cell.table_size) as r:
        idents: dict[str, tuple[Identifier, list[dict[str, Any]]]] = {}
        for t in range(trials):
            if only is not None and t not in only:
                continue
            item = items[t % len(items)]
            if item.name not in idents:
                specs = item_bodies(item, Path(tmp) / item.name)
                ident = Identifier(segment_params=seg_params)  # as the node runs it: this cell's workspace
                ident.set_bodies(specs)
                idents[item.name] = (ident, specs)
            ident, specs = idents[item.name]
            meshes = {s["id"]: item.meshes[int(s["id"])] for s in specs}
            lay = None
            for attempt in range(12):
                try:
                    lay = _layout(meshes, seed * 1000 + t * 20 + attempt, seg_params.exclude_discs)
                    break
                except LayoutError as e:
                    # a big item may not fit on the table at once: every third failure leaves the part that did
                    # not fit out (it must then be reported missing, which is scored too)
                    if attempt % 3 == 2 and len(meshes) > 1:
                        log.info("trial %d: %s; leaving it out", t, e)
                        meshes.pop(e.part)
            if lay is None:
                log.warning("trial %d: %s does not fit on the table; skipped", t, item.name)
                continue
            present = [s for s in specs if s["id"] in lay]
            view = r.render([(s["meshes"][0]["path"], lay[s["id"]]) for s in present])
            rng = np.random.default_rng(seed * 7919 + t)
            depth = apply_depth_noise(view.depth, view.K, rng) if noise else view.depth
            c0 = time.process_time()
            res = ident.detect(depth, view.K, view.T_world_optical,
                               segmentation=view.segmentation if oracle else None)
            cpu.append(time.process_time() - c0)
            seconds.append(res.seconds)
            groups = {s["id"]: int(item.equivalence[int(s["id"])]) for s in specs}
            trial_rows = match_errors(res, ident.bodies, lay, groups)
            rows += trial_rows
            n_ok = sum(rw["identified"] for rw in trial_rows)
            absent = {s["id"] for s in specs} - set(lay)
            # a detection of a group with more detections than parts present is a false positive
            n_fp = 0
            for g in set(groups.values()):
                n_det = sum(1 for d in res.detections if d.body is not None and groups[d.body.id] == g)
                n_fp += max(0, n_det - sum(1 for i in lay if groups[i] == g))
            false_pos += n_fp
            per_trial.append({"trial": t, "item": item.name, "parts": len(trial_rows), "identified": n_ok,
                              "absent": len(absent), "false_positives": n_fp, "unknown": len(res.unknown),
                              "seconds": round(res.seconds, 3),
                              "per_part": [{"id": rw["id"], "identified": rw["identified"],
                                            "trans_mm": None if rw["trans_m"] is None else round(1e3 * rw["trans_m"], 2),
                                            "rot_deg": None if rw["rot_rad"] is None
                                            else round(float(np.degrees(rw["rot_rad"])), 2)}
                                           for rw in trial_rows]})
            log.info("trial %d %-22s %d/%d identified, %d left out, %d false positives, %d unknown, %.2f s", t,
                     item.name, n_ok, len(trial_rows), len(absent), n_fp, len(res.unknown), res.seconds)
    ok = [rw for rw in rows if rw["identified"]]
    tr = np.array([rw["trans_m"] for rw in ok]) * 1e3 if ok else np.array([np.nan])
    rot = np.degrees(np.array([rw["rot_rad"] for rw in ok])) if ok else np.array([np.nan])
    summary = {
        "identified": round(len(ok) / max(len(rows), 1), 4),
        "trans_mm": {"median": round(float(np.median(tr)), 3), "p95": round(float(np.percentile(tr, 95)), 3)},
        "rot_deg": {"median": round(float(np.median(rot)), 3), "p95": round(float(np.percentile(rot, 95)), 3)},
        "seconds": round(float(np.mean(seconds)) if seconds else float("nan"), 3),
    }
    return {"summary": summary, "trials": per_trial, "parts": len(rows), "false_positives": false_pos,
            "cpu_seconds": round(float(np.mean(cpu)) if cpu else float("nan"), 3),
            "noise": noise, "oracle": oracle}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-eval perception", description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-noise", action="store_true", help="ideal depth (the D435 noise model is on by default)")
    ap.add_argument("--oracle", action="store_true",
                    help="ORACLE: candidates from the simulator's segmentation (evaluation only)")
    ap.add_argument("--config", default=None, help="cell params YAML (default config/cell.yaml)")
    ap.add_argument("--only", type=int, nargs="+", default=None, help="run only these trial numbers")
    ap.add_argument("--verbose", action="store_true", help="per-trial, per-part report (misses with their errors)")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if not args.json else logging.WARNING, format="%(message)s")
    t0 = time.perf_counter()
    out = run(args.trials, args.seed, noise=not args.no_noise, oracle=args.oracle, config=args.config,
              only=set(args.only) if args.only else None)
    s = out["summary"]
    if True:  # the human summary always; with --json the JSON object follows as the last line
        print(f"perception over {args.trials} trials ({out['parts']} parts, noise {'on' if out['noise'] else 'off'}"
              f"{', ORACLE segmentation' if out['oracle'] else ''}; {time.perf_counter() - t0:.1f} s total)")
        print(f"  identified      {100 * s['identified']:.1f} %   (target >= {100 * TARGET['identified']:.0f} %)")
        print(f"  translation     median {s['trans_mm']['median']:.2f} mm, p95 {s['trans_mm']['p95']:.2f} mm"
              f"   (target median <= {TARGET['trans_mm']} mm)")
        print(f"  rotation        median {s['rot_deg']['median']:.2f} deg, p95 {s['rot_deg']['p95']:.2f} deg"
              f"   (target median <= {TARGET['rot_deg']} deg, modulo symmetry)")
        print(f"  false positives {out['false_positives']} (detections of parts left off the table)")
        print(f"  runtime         {s['seconds']:.2f} s per capture (wall clock, this machine's load included; "
              f"{out['cpu_seconds']:.2f} s CPU, all threads)")
    if args.verbose:
        for tr in out["trials"]:
            miss = []
            for pp in tr["per_part"]:
                if not pp["identified"]:
                    why = ("not detected" if pp["trans_mm"] is None
                           else f"{pp['trans_mm']:.1f} mm, {pp['rot_deg']:.1f} deg")
                    miss.append(f"{pp['id']} ({why})")
            print(f"  trial {tr['trial']:3d} {tr['item']:22s} {tr['identified']}/{tr['parts']}"
                  + (f"  missed: {', '.join(miss)}" if miss else ""))
    if args.json:
        print(json.dumps(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
