"""`m2s-eval cell`: the full cell (arms, perception, planner) over random layouts; average completion rate.

ACR = mean over trials of steps done / steps total (the paper's Table IV, in simulation); a step is done only when
the world fastened every part of it at a design pose (`noisy`, ground truth moved 50 mm / 20 deg per part, must give
0). Failed trials are counted by the kind of their reason (off_target, no_path, ...). Each pose source gets
its own cell bring-up (the pose estimator's checkpoint is a node parameter); each trial is a fresh job with its
own layout seed, set on the executive with a parameter change, then `/assemble`.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from m2s_ros.core.cell_config import REPO_ROOT

ITEMS = {  # the paper's four real-world items (Table IV) at their real sizes, docs/items.md: name -> item reference
    "stool": "generated:demo_stool",  # FLISAT-like
    "shelf": "generated:variera:0",  # VARIERA-like shelf insert, 32 x 28 x 16 cm
    "chair": "generated:sundvik:0",  # the real SUNDVIK meshes (IKEA-Manual), scaled to 56 cm high
    "box": "generated:knagglig:0",  # KNAGGLIG-like box, 46 x 31 x 25 cm
}
POSE_SOURCES = {  # name -> (job pose_source, pose_estimator checkpoint or None)
    "ground_truth": ("ground_truth", None),
    "noisy": ("noisy", None),
    "mean_max": ("model", REPO_ROOT / "m2s_ros" / "assets" / "models" / "pose_mean_max.pt"),
    "ours": ("model", REPO_ROOT / "m2s_ros" / "assets" / "models" / "pose_ours.pt"),
}
NODES = ["cell_sim", "left_arm_driver", "right_arm_driver", "scene_perception", "manual_planner",
         "pose_estimator", "motion_planner", "assembly_executive"]


def _job_file(folder: Path, name: str, item: str, pose_source: str, perception: str, seed: int) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(
        "assembly_executive:\n  ros__parameters:\n    job:\n"
        f"      name: {name}\n      item: '{item}'\n      planner: annotated\n      pose_source: {pose_source}\n"
        f"      perception: {perception}\n      layout_seed: {seed}\n")
    return path


def failure_kind(reason: str) -> str:
    """The code of a failure: `off_target: p1 is ...` -> off_target; an exception's name in front is skipped
    (`StepFailure: no_path: ...` -> no_path)."""
    parts = [t.strip() for t in reason.split(":")]
    if len(parts) > 1 and parts[0].endswith(("Failure", "Error", "Exception")) and parts[1]:
        return parts[1].split()[0]
    return parts[0].split()[0] if parts[0] else "unknown"


def _set_param(cell: Any, node: str, name: str, value: str) -> None:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    res = cell._call(SetParameters, f"/{node}/set_parameters", req, 10.0)
    if not res.results[0].successful:
        raise RuntimeError(f"cannot set {node}.{name}: {res.results[0].reason}")


def run(items: list[str], sources: list[str], trials: int, perception: str, domain_id: int,
        quiet: bool = False, first_layout: int = 100) -> dict[str, Any]:
    from m2s_ros.ros.testing import running_cell

    say = (lambda *_a: None) if quiet else (lambda m: print(m, flush=True))
    rows = []
    work = REPO_ROOT / "runs" / "eval" / time.strftime("cell-%Y%m%d-%H%M%S")  # under the nodes' roots
    work.mkdir(parents=True, exist_ok=True)
    for source in sources:
        pose_source, checkpoint = POSE_SOURCES[source]
        if checkpoint is not None and not checkpoint.exists():
            say(f"{source}: checkpoint {checkpoint} absent: row left out")
            continue
        nodes = [n for n in NODES if not (checkpoint is None and n == "pose_estimator")]
        if perception == "oracle":
            nodes = [n for n in nodes if n != "scene_perception"]
        node_args = {"assembly_executive": ["-p", f"run_root:={work / 'runs'}"]}
        if checkpoint is not None:
            node_args["pose_estimator"] = ["-p", f"checkpoint:={checkpoint}"]
        per_item: dict[str, Any] = {}
        reasons: dict[str, int] = {}
        matches = 0
        t_source = time.monotonic()
        with running_cell(nodes=nodes, domain_id=domain_id, run_dir=work / f"cell_{source}",
                          node_args=node_args) as cell:
            for item in items:
                rates = []
                for trial in range(trials):
                    name = f"eval_{source}_{item}_{trial}"
                    job = _job_file(work, name, ITEMS[item], pose_source, perception, seed=first_layout + trial)
                    _set_param(cell, "assembly_executive", "job", str(job))
                    t0 = time.monotonic()
                    ok, msg = cell.call_trigger("/assemble", timeout=1200.0)
                    try:
                        res = json.loads(msg)
                    except json.JSONDecodeError:
                        res = {"steps_done": 0, "steps_total": 0, "error": msg}
                    total = max(1, int(res.get("steps_total") or 0))
                    rates.append(int(res.get("steps_done") or 0) / total if res.get("steps_total") else 0.0)
                    matches += bool(res.get("matches_design"))
                    why = res.get("failed") or res.get("error")
                    if why:
                        kind = failure_kind(str(why))
                        reasons[kind] = reasons.get(kind, 0) + 1
                    say(f"  {source:>12} {item:>6} trial {trial + 1}/{trials} (layout {first_layout + trial}): "
                        f"{res.get('steps_done')}/"
                        f"{res.get('steps_total')} steps in {time.monotonic() - t0:.0f} s "
                        f"{'' if ok else '(' + str(res.get('failed') or res.get('error')) + ')'}")
                per_item[item] = round(sum(rates) / len(rates), 3)
        acr = round(sum(per_item.values()) / len(per_item), 3) if per_item else 0.0
        rows.append({"poses": source, "per_item": per_item, "acr": acr, "failures": dict(sorted(reasons.items())),
                     "matches_design": matches, "runs": trials * len(items),
                     "minutes": round((time.monotonic() - t_source) / 60, 1)})
    from m2s_ros.core.sim.design import DEFAULT_CAPTURE_ANGLE, DEFAULT_CAPTURE_POSITION

    # every job here keeps the default capture range of the world's insertion check
    capture = {"position_mm": round(1e3 * DEFAULT_CAPTURE_POSITION, 2),
               "angle_deg": round(math.degrees(DEFAULT_CAPTURE_ANGLE), 2)}
    return {"rows": rows, "trials": trials, "layouts": [first_layout, first_layout + trials - 1],
            "perception": perception, "capture": capture}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="m2s-eval cell", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--items", default=",".join(ITEMS), help=f"comma-separated subset of {','.join(ITEMS)}")
    p.add_argument("--poses", default=",".join(POSE_SOURCES), help=f"subset of {','.join(POSE_SOURCES)}")
    p.add_argument("--perception", choices=["registration", "oracle"], default="registration")
    p.add_argument("--domain-id", type=int, default=61)
    p.add_argument("--first-layout", type=int, default=100,
                   help="layout seed of the first trial (trial k uses first + k): seeds nobody tuned on")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    items = [i for i in a.items.split(",") if i]
    sources = [s for s in a.poses.split(",") if s]
    for name, table in ((items, ITEMS), (sources, POSE_SOURCES)):
        bad = [n for n in name if n not in table]
        if bad:
            p.error(f"unknown {bad}; choose from {list(table)}")
    result = run(items, sources, a.trials, a.perception, a.domain_id, quiet=a.json, first_layout=a.first_layout)
    cap = result["capture"]
    print(f"\nAverage completion rate over {a.trials} trial(s) per item (layouts {a.first_layout}-"
          f"{a.first_layout + a.trials - 1}; perception: {a.perception}; a step counts "
          f"when the world fastened its parts at a design pose, capture range {cap['position_mm']:g} mm / "
          f"{cap['angle_deg']:g} deg)")
    print(f"{'poses':>14} " + " ".join(f"{i:>7}" for i in items) + "     ACR  as designed  minutes  failures by kind")
    for r in result["rows"]:
        fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "none"
        print(f"{r['poses']:>14} " + " ".join(f"{r['per_item'].get(i, float('nan')):>7.2f}" for i in items)
              + f"  {r['acr']:>6.2f}  {r['matches_design']:>5}/{r['runs']:<5}  {r['minutes']:>7}  {fails}")
    if a.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
