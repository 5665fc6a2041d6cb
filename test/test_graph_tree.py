"""Graph invariants (property tests) and the graph helpers: validation, feasible orders, parallel groups,
equivalence from relations, names and shape descriptors."""
from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from m2s_ros.core.graph.tree import (AssemblyGraph, TreeError, canonical, collapse_wrappers,
                                     equivalence_from_descriptors, equivalence_from_names,
                                     equivalence_from_relation, leaves, node_sets, tree_from_node_sets,
                                     tree_from_steps, validation_errors)


def random_tree(parts: list[int], rng: random.Random):
    """A valid tree over ``parts``: split into 2..4 groups, recursively."""
    if len(parts) == 1:
        return parts[0]
    parts = parts[:]
    rng.shuffle(parts)
    k = rng.randint(2, min(4, len(parts)))
    cuts = sorted(rng.sample(range(1, len(parts)), k - 1))
    groups = [parts[a:b] for a, b in zip([0] + cuts, cuts + [len(parts)])]
    return [random_tree(g, rng) for g in groups]


def shuffled(tree, rng: random.Random):
    if not isinstance(tree, list):
        return tree
    kids = [shuffled(c, rng) for c in tree]
    rng.shuffle(kids)
    return kids


trees = st.builds(lambda n, seed: (n, random_tree(list(range(n)), random.Random(seed))),
                  st.integers(2, 14), st.integers(0, 10**6))


@settings(max_examples=150, deadline=None)
@given(trees)
def test_random_trees_are_valid_and_steps_are_feasible(nt) -> None:
    n, tree = nt
    assert validation_errors(tree, n) == []
    g = AssemblyGraph.from_nested(tree, n)
    steps = g.steps()
    assert len(steps) == len(node_sets(tree))
    done: set[tuple[int, ...]] = {(p,) for p in range(n)}
    for s in steps:
        # children before parents: every input exists already, inputs are disjoint and make up the step
        assert all(c in done for c in s.children)
        flat = [p for c in s.children for p in c]
        assert sorted(flat) == list(s.parts) and len(set(flat)) == len(flat) and len(s.children) >= 2
        for c in s.children:
            done.discard(c)
        done.add(s.parts)
    assert done == {tuple(range(n))}
    assert steps[-1].parts == tuple(range(n))
    # parallel groups: a partition of the steps; steps in one group are disjoint and only need earlier groups
    groups = g.parallel_groups()
    assert sorted(i for grp in groups for i in grp) == list(range(len(steps)))
    position = {i: k for k, grp in enumerate(groups) for i in grp}
    by_parts = {s.parts: s.id for s in steps}
    for grp in groups:
        used = [p for i in grp for p in steps[i].parts]
        assert len(used) == len(set(used))
    for s in steps:
        for c in s.children:
            if len(c) > 1:
                assert position[by_parts[c]] < position[s.id]


@settings(max_examples=100, deadline=None)
@given(trees, st.integers(0, 10**6))
def test_canonical_form_ignores_child_order_and_round_trips(nt, seed) -> None:
    n, tree = nt
    rng = random.Random(seed)
    assert canonical(shuffled(tree, rng)) == canonical(tree)
    assert canonical(tree_from_node_sets(node_sets(tree), range(n))) == canonical(tree)
    g1 = AssemblyGraph.from_nested(tree, n)
    g2 = AssemblyGraph.from_nested(shuffled(tree, rng), n)
    assert [s.to_json() for s in g1.steps()] == [s.to_json() for s in g2.steps()]  # deterministic order


@settings(max_examples=100, deadline=None)
@given(trees, st.integers(0, 10**6))
def test_every_mutation_is_caught(nt, seed) -> None:
    n, tree = nt
    rng = random.Random(seed)
    inner = [t for t in _lists(tree)]
    victim = rng.choice(inner)
    kind = rng.choice(["dup", "drop", "range", "wrap", "empty"])
    if kind == "dup":
        victim.append(rng.randrange(n))
        want = "appears twice"
    elif kind == "drop":
        leaf_pos = [i for i, c in enumerate(victim) if not isinstance(c, list)]
        if not leaf_pos:
            return
        victim.pop(rng.choice(leaf_pos))
        want = "parts missing from the tree"
    elif kind == "range":
        victim.append(n + rng.randrange(3))
        want = "is out of range 0.."
    elif kind == "wrap":
        victim[0] = [victim[0]]
        want = "joins nothing"
    else:
        victim.append([])
        want = "empty node"
    errs = validation_errors(tree, n)
    assert any(want in e for e in errs), (kind, errs)
    with pytest.raises(TreeError):
        AssemblyGraph.from_nested(tree, n)


def _lists(t):
    if isinstance(t, list):
        yield t
        for c in t:
            yield from _lists(c)


def test_steps_and_parallel_groups_of_a_table() -> None:
    # two leg pairs built at once, then the top
    g = AssemblyGraph.from_nested([[0, 1], [2, 3], 4], 5, [[0, 1, 2, 3]])
    assert [s.to_json() for s in g.steps()] == [
        {"id": 0, "children": [[0], [1]], "parts": [0, 1]},
        {"id": 1, "children": [[2], [3]], "parts": [2, 3]},
        {"id": 2, "children": [[4], [0, 1], [2, 3]], "parts": [0, 1, 2, 3, 4]},
    ]
    assert g.parallel_groups() == [[0, 1], [2]]
    j = g.to_json()
    assert j["equivalence"] == [[0, 1, 2, 3]]
    assert g.equivalent_pairs()[:3] == [(0, 1), (0, 2), (0, 3)]


def test_non_list_and_bad_equivalence() -> None:
    assert validation_errors(3, 4) == ["the tree must be a list of parts and subassemblies, got int 3"]
    with pytest.raises(TreeError, match=r"equivalence names unknown parts \[7\]"):
        AssemblyGraph.from_nested([0, 1], 2, [[0, 7]])


def test_collapse_wrappers() -> None:
    assert collapse_wrappers([[[0, [1]], 2]]) == [[0, 1], 2]


def test_equivalence_from_ikea_relation() -> None:
    rel = {"0": ["0", "2"], "1": ["1"], "2": ["0", "2"], "3": ["3"], "1,3": ["1,3"]}
    assert equivalence_from_relation(rel, 5) == [[0, 2], [1], [3], [4]]


def test_equivalence_from_names() -> None:
    names = {0: "Leg", 1: "seat", 2: "leg ", 3: "back  rest", 4: "back rest"}
    assert equivalence_from_names(names) == [[0, 2], [1], [3, 4]]


def test_equivalence_from_descriptors() -> None:
    d = {0: np.array([1.0, 2.0, 3.0]), 1: np.array([1.001, 2.0, 3.0]), 2: np.array([1.0, 2.5, 3.0]), 3: None}
    assert equivalence_from_descriptors(d, rtol=0.01) == [[0, 1], [2], [3]]


def test_tree_from_steps_with_several_joins_in_one_step() -> None:
    # IKEA-Manual style: step 0 shows two separate joins, named later as subassemblies
    steps = [[[5], [7], [6], [11], [4], [9], [8], [2]], [[5, 6, 7, 11], [10], [1]], [[1, 5, 6, 7, 10, 11], [3]],
             [[1, 3, 5, 6, 7, 10, 11], [2, 4, 8, 9]], [list(range(1, 12)), [0]]]
    tree = tree_from_steps(steps, range(12))
    assert canonical(tree) == canonical([0, [[8, 4, 2, 9], [[1, [7, 11, 6, 5], 10], 3]]])
    with pytest.raises(TreeError, match="overlap without one containing the other"):
        tree_from_steps([[[0, 1], [1, 2]]], range(3))
    assert leaves(tree_from_steps([], range(3))) == [0, 1, 2]
