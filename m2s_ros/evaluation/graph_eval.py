"""`m2s-eval graph`: assembly-tree prediction on IKEA-Manual, the benchmark's metrics.

    m2s-eval graph --dataset ../shared/datasets/ikea_manual --method recorded [--recorded DIR] [--json]

Prints the success-rate table (by part-count bucket and overall), success by part count, and the simple/hard
precision/recall/F1 table; with ``--json`` the last line is one JSON object (keys ``method``, ``items``,
``success_rate``, ``simple``, ``hard``, ``seconds``, plus details).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any, Callable

from m2s_ros.core.graph.baselines import GEO_CLUSTER_NOTE, geo_cluster, single_step
from m2s_ros.core.graph.data import ItemRecord, load_ikea
from m2s_ros.core.graph.metrics import ItemScore, score_item, summarise
from m2s_ros.core.graph.parse import ParseError, parse_tree_text
from m2s_ros.core.graph.shape import load_shape
from m2s_ros.core.graph.tree import Nested, TreeError, tree_from_steps, validation_errors

log = logging.getLogger("m2s_eval.graph")

METHODS = ("single_step", "geo_cluster", "annotated", "recorded", "vlm")
NOTES = {
    "single_step": "SingleStep baseline: one root joining every part",
    "geo_cluster": GEO_CLUSTER_NOTE,
    "annotated": "oracle: trees built from IKEA-Manual's own step annotations, not a prediction",
    "recorded": "recorded GPT-4o replies of the original Manual2Skill (tree.json), replayed, not a live model",
    "vlm": "live VLM through the openai backend (two-stage planner)",
}


def _recorded_dir(args: argparse.Namespace) -> Path:
    if args.recorded:
        return Path(args.recorded)
    return Path(args.dataset).parent / "manual2skill_gpt4o"


def predictor(method: str, args: argparse.Namespace) -> Callable[[ItemRecord], Nested | None]:
    """One function item -> predicted nested tree (None = no usable answer)."""
    if method == "single_step":
        return lambda rec: single_step(range(rec.parts_ct))
    if method == "geo_cluster":
        return lambda rec: geo_cluster(range(rec.parts_ct), {p: load_shape(rec.mesh_path(p))
                                                             for p in range(rec.parts_ct)})
    if method == "annotated":
        return lambda rec: tree_from_steps(rec.steps, range(rec.parts_ct))
    if method == "recorded":
        root = _recorded_dir(args)

        def rec_pred(rec: ItemRecord) -> Nested | None:
            path = root / rec.ref / "tree.json"
            try:
                # Scored as written: an invalid tree keeps only the nodes it got right (see metrics.score_item).
                return parse_tree_text(path.read_text())
            except (OSError, ParseError) as e:
                log.warning("%s: no recorded tree: %s", rec.ref, e)
                return None
        return rec_pred
    if method == "vlm":
        from m2s_ros.core.graph.planner import PlannerConfig, plan_ikea_item, make_backend

        backend = make_backend("openai", model=args.model, base_url=args.base_url)
        cfg = PlannerConfig(max_attempts=args.attempts, samples=args.samples)

        def vlm_pred(rec: ItemRecord) -> Nested | None:
            try:
                return plan_ikea_item(rec, backend, cfg, dataset_dir=Path(args.dataset)).tree
            except Exception as e:  # one failed item is scored zero, the run goes on
                log.warning("%s: planner failed: %s", rec.ref, e)
                return None
        return vlm_pred
    raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


def evaluate(records: list[ItemRecord], preds: dict[str, Nested | None]) -> tuple[list[ItemScore], float]:
    """Score every item; returns the scores and the seconds spent scoring (not predicting)."""
    t0 = time.perf_counter()
    scores = [score_item(preds.get(r.ref), r.tree, r.parts_ct, r.equivalence) for r in records]
    return scores, time.perf_counter() - t0


def format_tables(method: str, summary_json: dict[str, Any]) -> str:
    sr = summary_json["success_rate"]
    cols = ["2-4", "5-6", "7-8", "9+", "average"]
    lines = [f"method: {method}   items: {summary_json['items']}   ({NOTES.get(method, '')})", "",
             "success rate (%)  " + "".join(f"{c:>9}" for c in cols),
             "                 " + "".join(f"{sr[c]:>9.1f}" for c in cols), ""]
    byc = summary_json["success_by_part_count"]
    lines.append("success by part count: " + ", ".join(f"{n}: {v:.0f}%" for n, v in byc.items()))
    lines += ["", "matching (%)        precision   recall       f1"]
    for kind in ("simple", "hard"):
        m = summary_json[kind]
        lines.append(f"{kind:<18}{m['precision']:>11.1f}{m['recall']:>9.1f}{m['f1']:>9.1f}")
    lines += ["", "F1 by bucket (%)  " + "".join(f"{c:>9}" for c in cols[:-1])]
    for kind in ("simple", "hard"):
        lines.append(f"{kind:<17} " + "".join(f"{summary_json['by_bucket'][c][kind]['f1']:>9.1f}"
                                              for c in cols[:-1]))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="m2s-eval graph", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, help="IKEA-Manual folder (holds main_data.json)")
    ap.add_argument("--method", required=True, choices=METHODS)
    ap.add_argument("--recorded", help="recorded replies folder (default: <dataset>/../manual2skill_gpt4o)")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object with the results")
    ap.add_argument("--items", nargs="*", help="only these Category/name items")
    ap.add_argument("--per-item", action="store_true", help="include per-item scores in the JSON")
    ap.add_argument("--strict", action="store_true",
                    help="score an invalid predicted tree as no prediction (default: scored as written)")
    ap.add_argument("--model", default="gpt-4o", help="vlm: model name")
    ap.add_argument("--base-url", default=None, help="vlm: OpenAI-compatible endpoint (key from OPENAI_API_KEY)")
    ap.add_argument("--attempts", type=int, default=3, help="vlm: validation re-asks")
    ap.add_argument("--samples", type=int, default=1, help="vlm: k samples with a vote")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    t0 = time.perf_counter()
    try:
        records = load_ikea(args.dataset)
    except (OSError, ValueError) as e:
        print(f"error: cannot read the data set: {e}", file=sys.stderr)
        return 2
    if args.items:
        want = set(args.items)
        records = [r for r in records if r.ref in want]
    try:
        pred_fn = predictor(args.method, args)
    except Exception as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    preds: dict[str, Nested | None] = {}
    n_of = {r.ref: r.parts_ct for r in records}
    for r in records:
        try:
            preds[r.ref] = pred_fn(r)
        except TreeError as e:
            log.warning("%s: %s", r.ref, e)
            preds[r.ref] = None
    if args.strict:
        preds = {ref: (p if p is not None and not validation_errors(p, n_of[ref]) else None)
                 for ref, p in preds.items()}
    scores, score_s = evaluate(records, preds)
    summary = summarise(scores).to_json()
    out: dict[str, Any] = {"method": args.method, "items": summary["items"],
                           "success_rate": summary["success_rate"], "simple": summary["simple"],
                           "hard": summary["hard"], "seconds": round(time.perf_counter() - t0, 3),
                           "scoring_seconds": round(score_s, 4),
                           "success_by_part_count": summary["success_by_part_count"],
                           "by_bucket": summary["by_bucket"],
                           "invalid_predictions": summary["invalid_predictions"], "strict": bool(args.strict),
                           "note": NOTES[args.method]}
    if args.per_item:
        out["per_item"] = {r.ref: {"parts": s.n_parts, "exact": s.exact, "simple_f1": round(s.simple[2], 4),
                                   "hard_f1": round(s.hard[2], 4), "valid": s.valid, "error": s.error}
                           for r, s in zip(records, scores)}
    print(format_tables(args.method, summary))
    print(f"\nscoring {len(records)} items: {score_s * 1000:.1f} ms; total {out['seconds']:.2f} s")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
