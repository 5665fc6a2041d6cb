"""Tree metrics: hand cases with equivalent parts, a brute-force check over every relabelling, and the full
IKEA-Manual data set scored well under a second."""
from __future__ import annotations

import itertools
import random
import time
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from m2s_ros.core.graph.data import load_ikea
from m2s_ros.core.graph.metrics import bucket_of, score_item, summarise
from m2s_ros.core.graph.tree import canonical, inner_nodes, leaves, relabel

from test_graph_tree import random_tree

IKEA = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "ikea_manual"


def test_identical_trees() -> None:
    s = score_item([[0, 1], [2, 3], 4], [[3, 2], 4, [1, 0]], 5)
    assert s.exact and s.simple == (1.0, 1.0, 1.0) and s.hard == (1.0, 1.0, 1.0)


def test_single_step_against_deep_tree() -> None:
    s = score_item([0, 1, 2, 3], [[[0, 1], 2], 3], 4)
    assert not s.exact
    assert s.simple == pytest.approx((1.0, 1 / 3, 0.5))
    assert s.hard == (0.0, 0.0, 0.0)  # root children differ


def test_equivalent_parts_may_be_swapped() -> None:
    gt = [[0, 1], [2, 3]]
    pred = [[0, 2], [1, 3]]
    assert score_item(pred, gt, 4).simple_matches == 1  # only the root without equivalence
    s = score_item(pred, gt, 4, equivalence=[[1, 2]])
    assert s.exact and s.simple_matches == 3 and s.hard_matches == 3


def test_one_relabelling_for_the_whole_tree() -> None:
    # parts 0 and 1 are equivalent; the prediction uses 0 where the truth uses 1 in one node but not in another:
    # no single swap fixes both nodes, so only one of them may count.
    gt = [[[0, 2], 3], [1, 4], 5]
    pred = [[[1, 2], 3], [1, 4], 0, 5]  # invalid (1 twice) but scored as written
    s = score_item(pred, gt, 6, equivalence=[[0, 1]])
    assert not s.valid and not s.exact
    # {1,2} -> {0,2} needs 1->0; {1,2,3} -> {0,2,3} agrees; {1,4} needs 1->1; the root always matches.
    # Best: swap 0<->1 (3 matches), not 4.
    assert s.simple_matches == 3
    assert s.n_pred_nodes == 4


def test_hard_match_needs_children_to_map() -> None:
    gt = [[0, 1], [2, 3], 4]
    pred = [[0, 1, 2, 3], 4]
    s = score_item(pred, gt, 5)
    assert s.simple_matches == 1 and s.hard_matches == 0  # the root only; {0,1,2,3} is no gt node
    pred2 = [[0, 1], 2, 3, 4]
    s2 = score_item(pred2, gt, 5)
    assert s2.simple_matches == 2 and s2.hard_matches == 1  # {0,1} hard-matches; root children differ


def test_hard_with_identical_subassemblies() -> None:
    # two identical leg pairs (0,1) ~ (2,3) ~ ... swapped between subassemblies
    gt = [[0, 1], [2, 3], 4]
    pred = [[0, 3], [2, 1], 4]
    eq = [[0, 2], [1, 3]]
    s = score_item(pred, gt, 5, eq)
    assert s.exact and s.hard_matches == 3


def test_no_prediction_scores_zero() -> None:
    s = score_item(None, [[0, 1], 2], 3)
    assert s.simple == (0.0, 0.0, 0.0) and not s.exact and s.error == "no prediction"


def test_out_of_range_labels_never_match() -> None:
    s = score_item([[0, 9], 1, 2], [[0, 1], 2], 3)
    assert s.simple_matches == 0 and not s.valid


def test_buckets() -> None:
    assert [bucket_of(n) for n in (2, 4, 5, 6, 7, 8, 9, 19)] == ["2-4", "2-4", "5-6", "5-6", "7-8", "7-8", "9+", "9+"]


def _brute(pred, gt, n, groups):
    """Maximum matches over every group-preserving relabelling (reference implementation)."""
    best_s = best_h = 0
    exact = False
    perms_per_group = [list(itertools.permutations(g)) for g in groups]

    def keyed(tree, hard):
        out = Counter()
        for node in inner_nodes(tree):
            s = frozenset(leaves(node))
            if hard:
                kids = frozenset(frozenset(leaves(c)) for c in node if isinstance(c, list))
                out[(s, kids)] += 1
            else:
                out[s] += 1
        return out

    g_s, g_h = keyed(gt, False), keyed(gt, True)
    for choice in itertools.product(*perms_per_group):
        sigma = {a: b for g, p in zip(groups, choice) for a, b in zip(g, p)}
        t = relabel(pred, sigma)
        ps, ph = keyed(t, False), keyed(t, True)
        best_s = max(best_s, sum(min(c, g_s[k]) for k, c in ps.items()))
        best_h = max(best_h, sum(min(c, g_h[k]) for k, c in ph.items()))
        exact = exact or canonical(t) == canonical(gt)
    return best_s, best_h, exact


def _random_groups(n: int, rng: random.Random) -> list[list[int]]:
    ids = list(range(n))
    rng.shuffle(ids)
    groups, i = [], 0
    while i < n:
        k = rng.choice([1, 1, 2, 3])
        groups.append(sorted(ids[i:i + k]))
        i += k
    return groups


@settings(max_examples=200, deadline=None)
@given(st.integers(2, 7), st.integers(0, 10**6), st.booleans())
def test_metric_equals_brute_force_over_relabellings(n: int, seed: int, break_it: bool) -> None:
    rng = random.Random(seed)
    groups = _random_groups(n, rng)
    gt = random_tree(list(range(n)), rng)
    pred = random_tree(list(range(n)), rng) if rng.random() < 0.5 else relabel(gt, {
        a: b for g in groups for a, b in zip(g, rng.sample(g, len(g)))})
    if break_it and isinstance(pred, list):
        pred = pred + [rng.randrange(n)]  # a duplicate: scored as written
    s = score_item(pred, gt, n, groups)
    bs, bh, bexact = _brute(pred, gt, n, groups)
    assert (s.simple_matches, s.hard_matches) == (bs, bh)
    assert s.exact == (bexact and s.valid)
    if s.valid:
        # exact match <=> every node hard-matches
        assert s.exact == (s.hard_matches == s.n_pred_nodes == s.n_gt_nodes)


@pytest.mark.skipif(not (IKEA / "main_data.json").exists(), reason="IKEA-Manual data set not present")
def test_all_102_items_scored_well_under_a_second() -> None:
    recs = load_ikea(IKEA)
    assert len(recs) == 102 and max(r.parts_ct for r in recs) == 19
    rng = random.Random(0)
    preds = {}
    for r in recs:
        # the truth relabelled inside its groups: must be an exact match found without enumerating relabellings
        sigma = {a: b for g in r.equivalence for a, b in zip(g, rng.sample(g, len(g)))}
        preds[r.ref] = relabel(r.tree, sigma)
    t0 = time.perf_counter()
    scores = [score_item(preds[r.ref], r.tree, r.parts_ct, r.equivalence) for r in recs]
    dt = time.perf_counter() - t0
    assert dt < 0.5, dt
    assert all(s.exact and s.hard == (1.0, 1.0, 1.0) for s in scores)
    summ = summarise(scores).to_json()
    assert summ["success_rate"]["average"] == 100.0


@pytest.mark.skipif(not (IKEA / "main_data.json").exists(), reason="IKEA-Manual data set not present")
def test_recorded_replies_score_fast() -> None:
    from m2s_ros.core.graph.parse import parse_tree_text
    recorded = IKEA.parent / "manual2skill_gpt4o"
    recs = load_ikea(IKEA)
    preds = {r.ref: parse_tree_text((recorded / r.ref / "tree.json").read_text()) for r in recs}
    t0 = time.perf_counter()
    scores = [score_item(preds[r.ref], r.tree, r.parts_ct, r.equivalence) for r in recs]
    assert time.perf_counter() - t0 < 0.5
    assert sum(s.exact for s in scores) == 30
    assert sum(not s.valid for s in scores) == 28


def test_many_interchangeable_parts_stay_fast() -> None:
    # 19 identical parts (worse than any IKEA-Manual item): the search is bounded by group counts
    t0 = time.perf_counter()
    for seed in range(20):
        rng = random.Random(seed)
        gt = random_tree(list(range(19)), rng)
        pred = random_tree(list(range(19)), rng)
        s = score_item(pred, gt, 19, [list(range(19))])
        assert s.simple_matches >= 1  # the root
    assert time.perf_counter() - t0 < 3.0
