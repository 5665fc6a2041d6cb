"""Parsing what a VLM writes: every recorded GPT-4o reply of the 102 IKEA-Manual items, and hand-made messes."""
# flake8: noqa: E501  (pinned messages are kept whole so a diff shows exactly what changed)
from __future__ import annotations

import json
from pathlib import Path

import pytest

from m2s_ros.core.graph.parse import (ParseError, parse_part_list, parse_roles, parse_tree, parse_tree_text,
                                      read_literal)
from m2s_ros.core.graph.tree import TreeError

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
IKEA = DATASETS / "ikea_manual"
RECORDED = DATASETS / "manual2skill_gpt4o"

pytestmark = pytest.mark.skipif(not (IKEA / "main_data.json").exists(), reason="IKEA-Manual data set not present")


def _items() -> dict[str, dict]:
    if not (IKEA / "main_data.json").exists():
        return {}
    return {f"{i['category']}/{i['name']}": i for i in json.loads((IKEA / "main_data.json").read_text())}


ITEMS = _items()

# Recorded trees that are not valid trees for their item, with the exact reason (what the re-ask loop would send).
TREE_FAILURES = {
    'Bench/applaro_3': 'parts missing from the tree: [8, 9, 10, 11]',
    'Bench/hemnes_2': 'parts missing from the tree: [4, 5, 6, 7]',
    'Chair/agam': 'root: node with a single child [[[[8, 9], [[0, 3, 1], 4, 5, 2]], 6, 7]] joins nothing',
    'Chair/froset': 'part 7 appears twice (root[0][0][0][0][2] and root[0][1]); parts missing from the tree: [5]',
    'Chair/grubban': 'root: node with a single child [[[[0, 2, 3], 1, 4], 5]] joins nothing',
    'Chair/jokkmokk': 'parts missing from the tree: [6]',
    'Chair/jules_1': 'parts missing from the tree: [0, 1, 2, 3, 4, 5]',
    'Chair/nilsolle': 'parts missing from the tree: [4]',
    'Chair/poang_2': 'root: node with a single child [[[[[[8, 9, 10, 4], 0], 5, 6], 1, 2], 3, 7]] joins nothing',
    'Chair/sigurd': 'root: node with a single child [[[[[0, 4, 5], 3], 6], 7]] joins nothing; parts missing from the tree: [1, 2]',
    'Chair/sjalland': 'part 3 appears twice (root[0][0][0][0][1] and root[0][0][0][1])',
    'Chair/stig': 'part 6 appears twice (root[0][0][0][0][0][0][0][2] and root[0][1])',
    'Desk/alex': 'root: node with a single child [[[[[[[0, 1], 2, 3], 6], 4, 5], 7], [8, 9, 10]]] joins nothing',
    'Desk/flisat': 'root[2]: node with a single child [[[[[[[[0, 1, 4], 2], 14], 11], 13], 3, 12], 8, 9, 10]] joins nothing; part 0 appears twice (root[0][0][0][0][0] and root[2][0][0][0][0][0][0][0][0]); part 1 appears twice (root[0][0][0][0][1] and root[2][0][0][0][0][0][0][0][1]); part 4 appears twice (root[0][0][0][0][2] and root[2][0][0][0][0][0][0][0][2]); part 2 appears twice (root[0][0][0][1] and root[2][0][0][0][0][0][0][1]); part 14 appears twice (root[0][0][1] and root[2][0][0][0][0][0][1]); part 11 appears twice (root[0][1] and root[2][0][0][0][0][1])',
    'Misc/askholmen': 'root[0][0][0]: node with a single child [0] joins nothing',
    'Misc/lantliv': 'root: node with a single child [[[[3, 0, 1], 4, 6, 7], 2, 5]] joins nothing',
    'Misc/olivblad': 'parts missing from the tree: [12]',
    'Misc/satsumas_2': 'root: node with a single child [[[3, 4, 5, 9], [[0, 6], [1, 7], [2, 8]]]] joins nothing',
    'Misc/smussla': 'parts missing from the tree: [6, 7]',
    'Misc/vesken': 'part 3 appears twice (root[0][0][0][4] and root[0][1]); part 4 appears twice (root[0][0][0][5] and root[0][2]); part 5 appears twice (root[0][0][0][6] and root[0][3]); part 6 appears twice (root[0][0][0][7] and root[0][4])',
    'Misc/vittsjo_2': 'parts missing from the tree: [3]',
    'Shelf/vesken': 'part 0 appears twice (root[0][0][0][0][0] and root[0][0][1]); part 1 appears twice (root[0][0][0][0][1] and root[0][0][2]); part 2 appears twice (root[0][0][0][0][2] and root[0][0][3]); part 3 appears twice (root[0][0][0][0][3] and root[0][0][4]); part 0 appears twice (root[0][0][0][0][0] and root[1]); part 1 appears twice (root[0][0][0][0][1] and root[2]); part 2 appears twice (root[0][0][0][0][2] and root[3]); part 3 appears twice (root[0][0][0][0][3] and root[4]); parts missing from the tree: [8, 9, 10, 11, 12, 13, 14, 15]',
    'Table/klingsbo_1': 'parts missing from the tree: [6]',
    'Table/nesna': 'root: node with a single child [[[[4, 5, 6], 1, 7, 8, 9, 10], [0, 3, 11], 2]] joins nothing',
    'Table/sjalland': 'parts missing from the tree: [0, 1, 8, 9]',
    'Table/tornviken': 'root[0]: node with a single child [[[[[[[[[1, 2, 3], 4, 6], 5], 7], 9, 10], 11], 8]]] joins nothing; root[0][0]: node with a single child [[[[[[[[1, 2, 3], 4, 6], 5], 7], 9, 10], 11], 8]] joins nothing',
    'Table/vittsjo_1': 'part 3 appears twice (root[0][0][0] and root[1])',
    'Table/vittsjo_2': 'parts missing from the tree: [6]',
}

STAGE1_FAILURES = {
    'Misc/olivblad': 'part list: labels missing: [12]',
    'Table/klingsbo_1': 'part list: labels missing: [6]',
}


def test_there_are_102_recorded_items() -> None:
    assert len(ITEMS) == 102
    assert all((RECORDED / ref / "tree.json").exists() for ref in ITEMS)


@pytest.mark.parametrize("ref", sorted(ITEMS))
def test_recorded_tree_parses_or_fails_as_pinned(ref: str) -> None:
    text = (RECORDED / ref / "tree.json").read_text()
    n = ITEMS[ref]["parts_ct"]
    # Every reply is readable as a nested list; validity against the item is what varies.
    assert isinstance(parse_tree_text(text), list)
    if ref in TREE_FAILURES:
        with pytest.raises(TreeError) as e:
            parse_tree(text, n)
        assert str(e.value) == TREE_FAILURES[ref]
    else:
        tree = parse_tree(text, n)
        assert sorted(_leaves(tree)) == list(range(n))


@pytest.mark.parametrize("ref", sorted(ITEMS))
def test_recorded_part_list_parses_or_fails_as_pinned(ref: str) -> None:
    text = (RECORDED / ref / "stage1_output.json").read_text()
    n = ITEMS[ref]["parts_ct"]
    entries = parse_part_list(text)  # without a part count, every reply reads
    assert entries and all(e.name for e in entries)
    if ref in STAGE1_FAILURES:
        with pytest.raises(ParseError) as e:
            parse_part_list(text, n)
        assert str(e.value) == STAGE1_FAILURES[ref]
    else:
        assert [e.label for e in parse_part_list(text, n)] == list(range(n))


def test_pinned_failure_counts() -> None:
    assert len(TREE_FAILURES) == 28 and len(STAGE1_FAILURES) == 2


def test_number_lists_expand_to_one_entry_per_part() -> None:
    entries = parse_part_list((RECORDED / "Shelf/vesken/stage1_output.json").read_text(), 16)
    assert [e.name for e in entries[:5]] == ["side panel"] * 4 + ["shelf"]


def _leaves(n):
    return [n] if not isinstance(n, list) else [x for c in n for x in _leaves(c)]


# --- hand-made messes -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("text", [
    "[[0, 1], 2]",
    "```json\n[[0, 1], 2]\n```",
    "```\n[[0,1],2]\n```\nThat is the plan.",
    "Here is the tree:\n\n[[0, 1], 2]\n\nStep 1 joins parts 0 and 1.",
    json.dumps("\n[[0, 1],\n 2]\n"),
    json.dumps(json.dumps("[[0, 1], 2]")),
    "[[0, 1,], 2,]",
    "[['0', '1'], '2']",
    "((0, 1), 2)",
    "The parts [0] and [1] form one step, then part [2]:\n```python\n[[0, 1], 2]  # finished stool\n```",
    "[[0.0, 1], 2]",
])
def test_messy_tree_replies(text: str) -> None:
    assert parse_tree(text, 3) == [[0, 1], 2]


def test_longest_list_wins_over_inline_mentions() -> None:
    text = "Final answer: [[[0, 3], 1], 2] (see parts [3] and [1])"
    assert parse_tree(text, 4) == [[[0, 3], 1], 2]


@pytest.mark.parametrize("text, message", [
    ("", "the reply is empty"),
    ("I cannot see the manual.", "no bracketed list in the reply"),
])
def test_unreadable_tree_replies(text: str, message: str) -> None:
    with pytest.raises(ParseError, match=message):
        parse_tree(text, 3)


@pytest.mark.parametrize("tree, message", [
    ("[[0, 1], 1]", "part 1 appears twice (root[0][1] and root[1]); parts missing from the tree: [2]"),
    ("[[0, 1], 5, 2]", "root[1]: part 5 is out of range 0..2"),
    ("[[0], 1, 2]", "root[0]: node with a single child [0] joins nothing"),
    ("[[], 0, 1, 2]", "root[0]: empty node"),
    ("[[0, 1, 2]]", "root: node with a single child [[0, 1, 2]] joins nothing"),
    ("[[0, 'leg'], 1, 2]", "root[0][1]: 'leg' is neither a part id nor a list"),
])
def test_invalid_trees_name_the_problem(tree: str, message: str) -> None:
    with pytest.raises(TreeError) as e:
        parse_tree(tree, 3)
    assert str(e.value) == message


def test_collapse_removes_wrappers() -> None:
    assert parse_tree("[[[0, 1], [2]]]", 3, collapse=True) == [[0, 1], 2]


@pytest.mark.parametrize("text", [
    '[{"name": "leg", "label": 0}, {"name": "seat", "label": 1}]',
    "```json\n[{'name': 'leg', 'label': 0}, {'name': 'seat', 'label': 1},]\n```",
    'The parts are:\n[{"name": "leg", "number": [0]}, {"name": "seat", "number": [1]}]\nAll visible.',
    '[{name: leg, label: 0}, {name: seat, label: "1"}]',
])
def test_messy_part_lists(text: str) -> None:
    assert [(e.label, e.name) for e in parse_part_list(text, 2)] == [(0, "leg"), (1, "seat")]


def test_stray_quote_inside_a_name() -> None:
    text = '[{"name": "6" leg", "label": 0}, {"name": "seat", "label": 1}]'
    assert [e.name for e in parse_part_list(text, 2)] == ['6" leg', "seat"]


def test_broken_objects_fall_back_to_one_regex_per_entry() -> None:
    text = '[{"name": "leg" "extra, "label": 0}, {"name": "seat", "label": 1} oops'
    entries = parse_part_list(text)
    assert [e.label for e in entries] == [0, 1] and entries[1].name == "seat"


@pytest.mark.parametrize("text, n, message", [
    ('[{"name": "leg", "label": 0}, {"name": "leg", "label": 0}]', 2, "part list: labels given twice: [0]; labels missing: [1]"),
    ('[{"name": "leg", "label": 3}]', 1, "part list: labels out of range 0..0: [3]; labels missing: [0]"),
    ("no parts here", 1, "no part list (objects with name and label) in the reply"),
    ('[{"name": "leg"}]', 1, "part list entry 0 ('leg') has no label"),
])
def test_bad_part_lists(text: str, n: int, message: str) -> None:
    with pytest.raises(ParseError) as e:
        parse_part_list(text, n)
    assert str(e.value) == message


def test_roles() -> None:
    roles = parse_roles('```json\n[{"label": 0, "role": "carries the seat", "used": true},'
                        ' {"label": 1, "role": "spare", "used": "false"}]\n```')
    assert roles == {0: {"role": "carries the seat", "used": True}, 1: {"role": "spare", "used": False}}


def test_reader_never_evaluates() -> None:
    with pytest.raises(ParseError):
        read_literal("__import__('os').system('true')")
