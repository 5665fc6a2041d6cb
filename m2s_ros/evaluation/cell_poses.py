"""`m2s-eval cell-poses`: step poses on the drawings the cell itself makes, judged against the item's design.

For each cell item and layout seed, every manual step is drawn as the executive draws it (`prepare.step_drawing`,
576 px, the view seeded by the layout seed and the step) and the estimator gets only that drawing, each component's
cloud and meshes (in the item frame, which the estimator re-expresses in the cloud's own PCA frame) and the
equivalence. The truth (the design: every part at its item-frame place) is used only to score: per non-base
component, the position (mm) and rotation (deg) error of its pose relative to the step's base, up to the meshes'
symmetries and swaps of identical components (`demo_step_errors`); `within_capture` is the share within the world's
capture range (10 mm, 5 deg), `steps_ok` the share of steps with every component within it. CPU seconds per step.
Each failed step is told apart by `truth_beside_answer`: "search" when the truth explains the drawing better than
the answer, "drawing" when the drawing cannot tell them apart.
The main job is `demo_stool` at layout seed 3; report other seeds as unseen.

`--json`: the last line is one JSON object {item: {metric: value}, "all": {...}}.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from typing import Any, Sequence

import numpy as np

from m2s_ros.core.assembly.prepare import STEP_IMAGE_SIZE, step_camera, step_drawing
from m2s_ros.core.assembly.symmetry import mesh_symmetries
from m2s_ros.core.geometry import invert
from m2s_ros.core.mesh import sample_surface
from m2s_ros.core.model.evaluate import CAPTURE_M, CAPTURE_RAD
from m2s_ros.evaluation import markdown_table

log = logging.getLogger(__name__)

ITEMS = ("demo_stool", "variera_shelf", "knagglig_box", "sundvik_chair")


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


def relative_errors(P: np.ndarray, equiv: Sequence[int], base: int, syms: Sequence[Sequence[np.ndarray]],
                    meshes: Sequence[Sequence[Any]]) -> list[tuple[float, float]]:
    """Per component (m, rad): its predicted pose relative to the base against the design (the meshes are in the
    item frame: each true pose is the identity). The base may take any of its symmetric poses (the one that
    captures the most components wins); each component may take any symmetric pose of any equivalent slot (for an
    identical part stored elsewhere, the transform that lays its mesh onto the slot's)."""
    from m2s_ros.core.sim.design import shape_map

    C = len(P)
    lay = {(c, j): (np.eye(4) if c == j else shape_map(meshes[c][0].vertices, meshes[j][0].vertices))
           for c in range(C) for j in range(C) if equiv[j] == equiv[c] and (c == j or len(meshes[c]) == 1)}
    best: tuple[tuple[int, float], list[tuple[float, float]]] | None = None
    for Sb in syms[base]:
        A = Sb @ invert(P[base])
        errs = []
        for c in range(len(P)):
            Q = A @ P[c]
            e = min(((float(np.linalg.norm(Q[:3, 3] - G[:3, 3])), _angle(Q[:3, :3], G[:3, :3]))
                     for (a, j), M in lay.items() if a == c for G in (S @ M for S in syms[j])),
                    key=lambda x: x[0] / CAPTURE_M + x[1] / CAPTURE_RAD)
            errs.append(e)
        n = sum(te <= CAPTURE_M and re <= CAPTURE_RAD for te, re in errs)
        cost = sum(min(te / CAPTURE_M + re / CAPTURE_RAD, 100.0) for te, re in errs)
        if best is None or (n, -cost) > best[0]:
            best = ((n, -cost), errs)
    assert best is not None
    return best[1]


def truth_beside_answer(est: Any, image: np.ndarray, cam: Any, clouds: Sequence[np.ndarray], equiv: Sequence[int],
                        meshes: Sequence[Sequence[Any]], poses: Sequence[Any]) -> dict[str, Any]:
    """The truth scored with the estimator's own render score beside its answer, on the drawing at full size
    (truncated two-way chamfer, px; lower is better): `miss` is "search" where the truth explains the drawing
    better (the search missed it) and "drawing" where it does not (the drawing cannot tell them apart), for
    the drawing-decided estimators only. Scoring only: the estimator never sees the truth."""
    from m2s_ros.core.model.drawing import Drawing, DrawingPoseEstimator

    if not isinstance(est, DrawingPoseEstimator):
        return {}
    comps = est._components(clouds, equiv, meshes)
    drawing = Drawing.from_image(image, max(np.shape(image)[:2]))
    s_true = cam.scale * drawing.size / np.shape(image)[0]
    T_true = [cam.T_cam_world @ c.T_in_canon for c in comps]
    R_true = np.stack([T[:3, :3] for T in T_true])
    t_true = np.stack([T[:3, 3] for T in T_true])
    # the answer's scale is its own (the drawing's is not given): the one the search settled on, at full size
    s_ans = float(est.last_debug.get("s", s_true)) * drawing.size / Drawing.from_image(image).size \
        if est.last_debug else s_true
    R_ans = np.stack([p.T_cam_canon[:3, :3] for p in poses])
    t_ans = np.stack([p.T_cam_canon[:3, 3] for p in poses])
    truth = est.chamfer(drawing, comps, R_true, t_true, s_true)
    answer = est.chamfer(drawing, comps, R_ans, t_ans, s_ans)
    return {"truth_chamfer": round(truth, 3), "answer_chamfer": round(answer, 3),
            "miss": "search" if truth < answer - 0.01 else "drawing"}


def evaluate(items: Sequence[str], seeds: Sequence[int], method: str = "ours", progress: bool = False
             ) -> tuple[dict[str, dict[str, float]], list[dict[str, Any]]]:
    """({item: metrics, "all": metrics}, per-step rows)."""
    from m2s_ros.core.furniture import generator
    from m2s_ros.core.model.drawing import make_estimator

    makers = {"demo_stool": generator.demo_stool, "variera_shelf": generator.variera_shelf,
              "knagglig_box": generator.knagglig_box, "sundvik_chair": generator.sundvik_chair}

    est = make_estimator(method)
    rows: list[dict[str, Any]] = []
    for name in items:
        item = makers[name]()
        for seed in seeds:
            for k, comps in enumerate(item.tree_steps()):
                parts = sorted(p for c in comps for p in c)
                image = step_drawing(item, parts, seed=seed + 1000 * (k + 1), size=STEP_IMAGE_SIZE)
                cam = step_camera(item, parts, seed=seed + 1000 * (k + 1), size=STEP_IMAGE_SIZE)
                meshes = [[item.meshes[p] for p in c] for c in comps]
                clouds = [np.concatenate([sample_surface(m, 600, seed=seed + 17 * p)[0] for m, p in zip(ms, c)])
                          for ms, c in zip(meshes, comps)]
                equiv = [int(item.equivalence[c[0]]) if len(c) == 1 else 1000 + i for i, c in enumerate(comps)]
                t0 = time.process_time()
                poses = est.estimate(image, clouds, equiv, meshes=meshes)
                cpu = time.process_time() - t0
                P = np.stack([p.T_cam_mesh for p in poses])
                base = int(np.argmax([sum(m.area for m in ms) for ms in meshes]))
                errs = relative_errors(P, equiv, base, [mesh_symmetries(ms) for ms in meshes], meshes)
                others = [e for c, e in enumerate(errs) if c != base]
                ok = [te <= CAPTURE_M and re <= CAPTURE_RAD for te, re in others]
                rows.append({"item": name, "seed": seed, "step": k + 1, "components": len(comps), "cpu_s": cpu,
                             "errors_mm": [round(te * 1000, 1) for te, _ in others],
                             "errors_deg": [round(float(np.degrees(re)), 2) for _, re in others],
                             "within": ok, "confidence": [round(float(p.confidence), 3) for p in poses],
                             **truth_beside_answer(est, image, cam, clouds, equiv, meshes, poses)})
                if progress:
                    log.info("%s seed %d step %d: %s mm, %.1f s", name, seed, k + 1, rows[-1]["errors_mm"], cpu)
    out: dict[str, dict[str, float]] = {}
    for key in list(items) + ["all"]:
        sel = [r for r in rows if key == "all" or r["item"] == key]
        comps = [w for r in sel for w in r["within"]]
        mm = [e for r in sel for e in r["errors_mm"]]
        out[key] = {"steps": len(sel), "components": len(comps),
                    "within_capture": float(np.mean(comps)) if comps else float("nan"),
                    "steps_ok": float(np.mean([all(r["within"]) for r in sel])) if sel else float("nan"),
                    "median_mm": float(np.median(mm)) if mm else float("nan"),
                    "cpu_s_median": float(np.median([r["cpu_s"] for r in sel])) if sel else float("nan"),
                    # failed steps by why: the search missed a truth that explains the drawing better, or not
                    "failed_search": sum(not all(r["within"]) and r.get("miss") == "search" for r in sel),
                    "failed_drawing": sum(not all(r["within"]) and r.get("miss") == "drawing" for r in sel)}
    return out, rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-eval cell-poses", description=__doc__.splitlines()[0])
    ap.add_argument("--items", default=",".join(ITEMS), help=f"comma-separated, of {', '.join(ITEMS)}")
    ap.add_argument("--seeds", default="11,12,13", help="layout seeds (the main job uses 3: report others)")
    ap.add_argument("--method", default="ours", choices=("ours", "search", "network"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    items = [s for s in a.items.split(",") if s]
    seeds = [int(s) for s in a.seeds.split(",") if s]
    out, rows = evaluate(items, seeds, a.method, progress=True)
    print(f"step poses on the cell's own drawings ({a.method}; seeds {seeds}); capture 10 mm / 5 deg relative to "
          "the step's base")
    print(markdown_table(["item", "steps", "components", "within_capture", "steps_ok", "median error (mm)",
                          "CPU s/step (median)", "failed: search / drawing"],
                         [[key, str(m["steps"]), str(m["components"]), f"{m['within_capture']:.2f}",
                           f"{m['steps_ok']:.2f}", f"{m['median_mm']:.1f}", f"{m['cpu_s_median']:.1f}",
                           f"{m['failed_search']} / {m['failed_drawing']}"]
                          for key, m in out.items()]))
    if a.json:
        print(json.dumps({**out, "_rows": rows}, default=float))
    return 0
