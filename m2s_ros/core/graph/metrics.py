"""IKEA-Manual tree metrics, equivalence-aware and exact.

Definitions (shared/datasets/README.md): a node is the set of part ids beneath it; only non-leaf nodes count. A
predicted node *simple-matches* a ground-truth node when they cover the same part set; it *hard-matches* when in
addition the sets of part-sets of their non-leaf children are equal. Precision = matches / predicted non-leaf
nodes, recall = matches / ground-truth non-leaf nodes, F1 their harmonic mean (0 if either is 0), per item, then
averaged. *Exact match*: every node has the same children as its ground-truth counterpart, children unordered.

Equivalence: a prediction counts if some relabelling sigma among equivalent parts (one permutation of the item's
parts that maps each part to a part of its group) makes it match. We maximise the number of matches over sigma
exactly, without enumerating relabellings:

* Exact match: replace every leaf by its group index and compare canonical forms. Two valid trees are equal up to
  a group-preserving relabelling iff these coloured canonical forms are equal (an isomorphism of the coloured
  trees maps leaves to leaves of the same colour bijectively, which is such a relabelling, and vice versa).
* Simple/hard counts: a set of pairs (P_i -> G_i) is realisable by one sigma iff, for every part, the pair
  (membership signature over the P_i, group) has the same multiset on the prediction side as (membership over the
  G_i, group) on the ground-truth side (sigma must map each Venn cell onto the matching cell, group by group).
  The test is monotone, so a branch-and-bound search over candidate pairs (only pairs whose group counts agree)
  finds the maximum. Items without interchangeable parts reduce to set intersection.
"""
from __future__ import annotations

import itertools
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

from .tree import Nested, canonical, colour_map, inner_nodes, leaves, validation_errors

log = logging.getLogger(__name__)

BUCKETS: tuple[tuple[str, int, int], ...] = (("2-4", 2, 4), ("5-6", 5, 6), ("7-8", 7, 8), ("9+", 9, 10**9))


def bucket_of(n_parts: int) -> str:
    for name, lo, hi in BUCKETS:
        if lo <= n_parts <= hi:
            return name
    return "other"


def _prf(matches: int, n_pred: int, n_gt: int) -> tuple[float, float, float]:
    p = matches / n_pred if n_pred else 0.0
    r = matches / n_gt if n_gt else 0.0
    f = 2 * p * r / (p + r) if p > 0 and r > 0 else 0.0
    return p, r, f


@dataclass(frozen=True)
class _Node:
    parts: frozenset[int]
    kids: tuple[frozenset[int], ...]  # distinct part sets of non-leaf children


def _nodes(tree: Nested) -> list[_Node]:
    out = []
    for n in inner_nodes(tree):
        kids = {frozenset(leaves(c)) for c in n if isinstance(c, list)}
        out.append(_Node(frozenset(leaves(n)), tuple(sorted(kids, key=lambda s: (len(s), sorted(s))))))
    return out


def _ccount(s: Iterable[int], col: Mapping[int, int]) -> tuple:
    return tuple(sorted(Counter(col[x] for x in s).items()))


class _Realisable:
    """Incremental check that pairs (pred set -> gt set) admit one group-preserving relabelling."""

    def __init__(self, universe: Sequence[int], col: Mapping[int, int]):
        self.universe = list(universe)
        self.col = col

    def ok(self, pairs: Sequence[tuple[frozenset[int], frozenset[int]]]) -> bool:
        sig_p = dict.fromkeys(self.universe, 0)
        sig_g = dict.fromkeys(self.universe, 0)
        for i, (p, g) in enumerate(pairs):
            bit = 1 << i
            for x in p:
                sig_p[x] |= bit
            for y in g:
                sig_g[y] |= bit
        a = Counter((sig_p[x], self.col[x]) for x in self.universe)
        b = Counter((sig_g[y], self.col[y]) for y in self.universe)
        return a == b


def _max_matches(pred: list[_Node], gt: list[_Node], col: Mapping[int, int], universe: Sequence[int],
                 hard: bool) -> int:
    """Largest number of predicted nodes matched one-to-one to ground-truth nodes under one relabelling."""
    uni = set(universe)
    gcc = [_ccount(g.parts, col) for g in gt]
    # candidates[i] = list of (gt index, implied pairs) for predicted node i
    candidates: list[list[tuple[int, list[tuple[frozenset[int], frozenset[int]]]]]] = []
    for p in pred:
        cands = []
        if p.parts <= uni and all(k <= uni for k in p.kids):
            pc = _ccount(p.parts, col)
            for j, g in enumerate(gt):
                if gcc[j] != pc:
                    continue
                if not hard:
                    cands.append((j, [(p.parts, g.parts)]))
                    continue
                if len(p.kids) != len(g.kids):
                    continue
                for perm in _kid_bijections(p.kids, g.kids, col):
                    cands.append((j, [(p.parts, g.parts)] + perm))
        candidates.append(cands)

    # Identity relabelling first: it is optimal whenever no group has two members, and a good bound otherwise.
    gt_index: dict[Any, list[int]] = {}
    for j, g in enumerate(gt):
        gt_index.setdefault((g.parts, g.kids) if hard else g.parts, []).append(j)
    used: set[int] = set()
    best = 0
    for p in pred:
        for j in gt_index.get((p.parts, p.kids) if hard else p.parts, []):
            if j not in used:
                used.add(j)
                best += 1
                break
    if all(len(c) <= 1 for c in candidates) and best == sum(1 for c in candidates if c):
        return best

    check = _Realisable(universe, col)
    order = sorted(range(len(pred)), key=lambda i: (len(candidates[i]) == 0, -len(pred[i].parts)))
    order = [i for i in order if candidates[i]]
    # Bound: nodes can only match ground-truth nodes with the same group counts, one each.
    pcc = [_ccount(pred[i].parts, col) for i in order]
    best_box = [best]

    def bound(k: int, used_g: frozenset[int]) -> int:
        need = Counter(pcc[k:])
        have = Counter(gcc[j] for j in range(len(gt)) if j not in used_g)
        return sum(min(c, have[key]) for key, c in need.items())

    def dfs(k: int, pairs: list, used_g: frozenset[int], count: int) -> None:
        if count > best_box[0]:
            best_box[0] = count
        if k == len(order) or count + bound(k, used_g) <= best_box[0]:
            return
        for j, extra in candidates[order[k]]:
            if j in used_g:
                continue
            new = pairs + extra
            if check.ok(new):
                dfs(k + 1, new, used_g | {j}, count + 1)
        dfs(k + 1, pairs, used_g, count)

    dfs(0, [], frozenset(), 0)
    return best_box[0]


def _kid_bijections(pk: Sequence[frozenset[int]], gk: Sequence[frozenset[int]], col: Mapping[int, int]):
    """Every pairing of non-leaf children with equal group counts (hard match needs the child sets to map)."""
    pc = [_ccount(s, col) for s in pk]
    gc = [_ccount(s, col) for s in gk]
    if sorted(pc) != sorted(gc):
        return
    by_class: dict[tuple, tuple[list, list]] = {}
    for s, c in zip(pk, pc):
        by_class.setdefault(c, ([], []))[0].append(s)
    for s, c in zip(gk, gc):
        by_class[c][1].append(s)
    classes = list(by_class.values())
    for choice in itertools.product(*(itertools.permutations(g) for _, g in classes)):
        pairs = []
        for (ps, _), gs in zip(classes, choice):
            pairs.extend(zip(ps, gs))
        yield pairs


def coloured_canonical(tree: Nested, col: Mapping[int, int]) -> Any:
    """Canonical form with every leaf replaced by its group: equal iff equal up to group-preserving relabelling."""
    def paint(n: Nested) -> Any:
        if not isinstance(n, list):
            return ("c", col.get(n, -1 - n))
        return tuple(sorted((paint(c) for c in n), key=repr))
    return paint(tree)


@dataclass
class ItemScore:
    """One item's scores; ``valid`` says whether the prediction was a valid tree."""

    n_parts: int
    exact: bool
    simple: tuple[float, float, float]
    hard: tuple[float, float, float]
    simple_matches: int
    hard_matches: int
    n_pred_nodes: int
    n_gt_nodes: int
    valid: bool
    error: str = ""


def score_item(pred: Nested | None, gt: Nested, n_parts: int,
               equivalence: Iterable[Iterable[int]] | None = None) -> ItemScore:
    """Score one prediction against the ground truth. ``pred`` None (no answer) scores zero.

    An invalid prediction (duplicate or missing parts, single-child nodes) is scored as written: its nodes are the
    part sets beneath each list, so only nodes that coincide with ground-truth nodes count; it is never an exact
    match.
    """
    groups = [list(g) for g in (equivalence or [])]
    known = {p for g in groups for p in g}
    groups += [[p] for p in range(n_parts) if p not in known]
    col = colour_map(groups)
    gt_nodes = _nodes(gt)
    if pred is None or not isinstance(pred, list):
        return ItemScore(n_parts, False, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 0, 0, len(gt_nodes), False,
                         "no prediction")
    errs = validation_errors(pred, n_parts)
    pred_nodes = _nodes(pred)
    universe = list(range(n_parts))
    sm = _max_matches(pred_nodes, gt_nodes, col, universe, hard=False)
    hm = _max_matches(pred_nodes, gt_nodes, col, universe, hard=True)
    exact = not errs and coloured_canonical(pred, col) == coloured_canonical(gt, col)
    return ItemScore(n_parts, exact, _prf(sm, len(pred_nodes), len(gt_nodes)),
                     _prf(hm, len(pred_nodes), len(gt_nodes)), sm, hm, len(pred_nodes), len(gt_nodes),
                     not errs, "; ".join(errs))


@dataclass
class Summary:
    """Averages over items, overall and per bucket / part count (all as fractions 0..1)."""

    items: int
    success_rate: dict[str, float]
    success_by_count: dict[int, float]
    simple: dict[str, float]
    hard: dict[str, float]
    by_bucket: dict[str, dict[str, Any]] = field(default_factory=dict)
    invalid: int = 0

    def to_json(self, percent: bool = True) -> dict[str, Any]:
        k = 100.0 if percent else 1.0
        r = lambda x: round(k * x, 2)  # noqa: E731
        return {
            "items": self.items,
            "invalid_predictions": self.invalid,
            "success_rate": {b: r(v) for b, v in self.success_rate.items()},
            "success_by_part_count": {str(n): r(v) for n, v in sorted(self.success_by_count.items())},
            "simple": {m: r(v) for m, v in self.simple.items()},
            "hard": {m: r(v) for m, v in self.hard.items()},
            "by_bucket": {b: {"items": d["items"], "simple": {m: r(v) for m, v in d["simple"].items()},
                              "hard": {m: r(v) for m, v in d["hard"].items()}} for b, d in self.by_bucket.items()},
        }


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs) if xs else math.nan


def summarise(scores: Sequence[ItemScore]) -> Summary:
    """Success rate per bucket and overall; simple/hard P/R/F1 averaged over items (overall and per bucket)."""
    def prf_mean(ss: Sequence[ItemScore], which: str) -> dict[str, float]:
        trip = [getattr(s, which) for s in ss]
        return {"precision": _mean([t[0] for t in trip]), "recall": _mean([t[1] for t in trip]),
                "f1": _mean([t[2] for t in trip])}

    sr: dict[str, float] = {}
    by_bucket: dict[str, dict[str, Any]] = {}
    for name, lo, hi in BUCKETS:
        ss = [s for s in scores if lo <= s.n_parts <= hi]
        sr[name] = _mean([float(s.exact) for s in ss])
        by_bucket[name] = {"items": len(ss), "simple": prf_mean(ss, "simple"), "hard": prf_mean(ss, "hard")}
    sr["average"] = _mean([float(s.exact) for s in scores])
    by_count: dict[int, float] = {}
    for n in sorted({s.n_parts for s in scores}):
        by_count[n] = _mean([float(s.exact) for s in scores if s.n_parts == n])
    return Summary(items=len(scores), success_rate=sr, success_by_count=by_count,
                   simple=prf_mean(scores, "simple"), hard=prf_mean(scores, "hard"), by_bucket=by_bucket,
                   invalid=sum(1 for s in scores if not s.valid))


__all__ = ["BUCKETS", "bucket_of", "ItemScore", "Summary", "score_item", "summarise", "coloured_canonical",
           "canonical"]
