"""`m2s-bench motion`: random reachable pick-and-place queries in the cell, coal checker and pybullet checker.

Each query: a table with 3 parts (sticks lying flat, 25-45 mm thick; boards 15-25 mm thick standing on an edge, as
in a rack), their mesh frames offset from their geometry (as IKEA-Manual's assembled-item frames are); the arm
nearer a random part picks it from its home configuration and places it at a random free pose on the table, the other
arm standing at home as an obstacle. Reported per checker: success rate, RRT-Connect planning time (solve +
simplification + fine re-check, per call) median and p95, the solve alone, the whole query's time, collision checks
per second, joint path length, trajectory duration / time-optimal bound.

    python -m m2s_ros.evaluation.motion_bench [--queries N] [--seed S] [--no-pybullet] [--json]
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass

import numpy as np

from m2s_ros.core.cell_config import CellConfig, load_params
from m2s_ros.core.geometry import make_pose, pose_from_rpy

log = logging.getLogger(__name__)


def _box(ext, off) -> np.ndarray:
    e = np.asarray(ext, float) / 2
    return np.array([[sx * e[0], sy * e[1], sz * e[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) + off


@dataclass
class Query:
    parts: dict  # id -> (vertices in mesh frame, T_world_mesh)
    arm: str
    part: str
    target: np.ndarray  # T_world_mesh


def make_queries(cell: CellConfig, n: int, seed: int) -> list[Query]:
    """n random reachable queries (deterministic for a seed)."""
    rng = np.random.default_rng(seed)
    out: list[Query] = []
    while len(out) < n:
        parts, discs = {}, []
        for k in range(3):
            off = rng.uniform(-0.3, 0.3, 3)  # the mesh frame is not at the part's centre
            if rng.random() < 0.6:
                ext = [rng.uniform(0.25, 0.45), rng.uniform(0.025, 0.045), rng.uniform(0.025, 0.045)]
            else:
                ext = [rng.uniform(0.2, 0.32), rng.uniform(0.015, 0.025), rng.uniform(0.12, 0.22)]
            for _ in range(50):
                xy = rng.uniform([-0.35, -0.3], [0.35, 0.3])
                r = ext[0] / 2 + 0.06
                if all(np.linalg.norm(xy - c) > r + rc for c, rc in discs):
                    break
            else:
                continue
            discs.append((xy, r))
            T = pose_from_rpy([xy[0], xy[1], ext[2] / 2], [0, 0, rng.uniform(-np.pi, np.pi)]) @ make_pose(-off)
            parts[f"p{k}"] = (_box(ext, off), T, ext, off)
        if not parts:
            continue
        pid = str(rng.choice(sorted(parts)))
        verts, T, ext, off = parts[pid]
        centre = T[:3, 3] + T[:3, :3] @ off
        arm = min(cell.arms, key=lambda a: abs(cell.arms[a].base[0, 3] - centre[0]))
        base = cell.arms[arm].base[:3, 3]
        if not 0.2 < np.linalg.norm(centre[:2] - base[:2]) < 0.6:
            continue
        # A free target on the table within the arm's reach.
        for _ in range(100):
            ang = rng.uniform(-1.0, 1.0) + (0.0 if base[0] < 0 else np.pi)
            rad = rng.uniform(0.3, 0.55)
            xy = base[:2] + rad * np.array([np.cos(ang), np.sin(ang)])
            r = ext[0] / 2 + 0.06
            if abs(xy[0]) < 0.5 and abs(xy[1]) < 0.33 and all(
                    np.linalg.norm(xy - c) > r + rc for (c, rc), p in zip(discs, parts) if p != pid):
                break
        else:
            continue
        target = pose_from_rpy([xy[0], xy[1], ext[2] / 2], [0, 0, rng.uniform(-np.pi, np.pi)]) @ make_pose(-off)
        out.append(Query({k: (v[0], v[1]) for k, v in parts.items()}, arm, pid, target))
    return out


def run_queries(cell: CellConfig, params: dict, queries: list[Query], checker: str) -> dict:
    from m2s_ros.core.planning.planner import Holding, MotionPlanner, PlanningScene, ScenePart
    from m2s_ros.core.planning.rrt import seed_ompl

    seed_ompl(cell.seed)
    mp = MotionPlanner(cell, params, checker=checker)
    rrt_cpu: list[float] = []
    ok, plan_ms, rrt_ms, q_ms, lengths, ratios, reasons, durations = 0, [], [], [], [], [], {}, []
    for q in queries:
        scene = PlanningScene({k: ScenePart(k, T, [v]) for k, (v, T) in q.parts.items()},
                              arm_states={a: c.home for a, c in cell.arms.items()})
        t0 = time.perf_counter()
        pick = mp.plan_pick(q.arm, q.part, scene, cell.arms[q.arm].home)
        res = pick
        if pick.ok:
            res = mp.plan_place(q.arm, Holding(q.part, pick.T_tool_mesh, pick.width), q.target, scene, pick.q_end)
        q_ms.append(1e3 * (time.perf_counter() - t0))
        for r in (pick, res) if pick.ok else (pick,):
            if "plan_ms" in r.stats:
                plan_ms.append(r.stats["plan_ms"])
                rrt_ms.append(r.stats["rrt_ms"])
                rrt_cpu.append(r.stats["rrt_cpu_ms"])
                lengths.append(r.stats["path_length"])
            if r.ok and r.stats.get("bound", 0) > 0:
                ratios.append(r.stats["duration"] / r.stats["bound"])
                durations.append((r.stats["duration"], r.stats["bound"]))
        if pick.ok and res.ok:
            ok += 1
        else:
            reasons[res.reason] = reasons.get(res.reason, 0) + 1
    pct = lambda a, p: float(np.percentile(a, p)) if a else float("nan")  # noqa: E731
    return {
        "checker": checker,
        "queries": len(queries),
        "success": ok / max(1, len(queries)),
        "plan_ms": {"median": pct(plan_ms, 50), "p95": pct(plan_ms, 95)},
        "rrt_ms": {"median": pct(rrt_ms, 50), "p95": pct(rrt_ms, 95)},
        "rrt_cpu_ms": {"median": pct(rrt_cpu, 50), "p95": pct(rrt_cpu, 95)},
        "query_ms": {"median": pct(q_ms, 50), "p95": pct(q_ms, 95)},
        "checks_per_s": mp.stats["checks"] / mp.stats["check_s"] if mp.stats["check_s"] else 0.0,
        "check_us": 1e6 * mp.stats["check_s"] / max(1, mp.stats["checks"]),
        "path_length": pct(lengths, 50),
        # total duration / total time-optimal bound over every planned pick and place (1 = time-optimal)
        "duration_ratio": float(sum(d for d, _ in durations) / sum(b for _, b in durations)) if durations else float("nan"),
        "duration_ratio_max": float(max(ratios)) if ratios else float("nan"),
        "duration_s": pct([d for d, _ in durations], 50),
        "failures": reasons,
    }


def _table(rows: list[dict]) -> str:
    head = f"{'checker':9} {'ok':>6} {'plan ms med/p95':>16} {'rrt ms med':>10} {'rrt cpu':>7} {'query ms med':>12} " \
           f"{'checks/s':>9} {'us/check':>8} {'path rad':>8} {'dur/bound':>9}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['checker']:9} {100 * r['success']:5.1f}% {r['plan_ms']['median']:7.1f}/{r['plan_ms']['p95']:<8.1f} "
                     f"{r['rrt_ms']['median']:10.1f} {r['rrt_cpu_ms']['median']:7.1f} {r['query_ms']['median']:12.0f} {r['checks_per_s']:9.0f} "
                     f"{r['check_us']:8.1f} {r['path_length']:8.2f} {r['duration_ratio']:9.3f}")
        if r["failures"]:
            lines.append(f"{'':9} failures: {r['failures']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-bench motion", description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--no-pybullet", action="store_true", help="skip the pybullet comparison")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    cell = CellConfig.load(a.config)
    params = load_params(a.config, "motion_planner").get("planning", {})
    queries = make_queries(cell, a.queries, cell.seed if a.seed is None else a.seed)
    coal_r = run_queries(cell, params, queries, "coal")
    rows = [coal_r]
    pb_r = None
    if not a.no_pybullet:
        pb_r = run_queries(cell, params, queries, "pybullet")
        rows.append(pb_r)
    print(_table(rows))
    if a.json:
        out = {k: coal_r[k] for k in ("success", "plan_ms", "checks_per_s", "duration_ratio")}
        out.update({k: coal_r[k] for k in ("queries", "rrt_ms", "rrt_cpu_ms", "query_ms", "check_us", "path_length", "duration_ratio_max",
                                           "duration_s", "failures")})
        out["pybullet"] = {k: v for k, v in pb_r.items() if k != "checker"} if pb_r else {}
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
