"""The hierarchical assembly graph: a tree over parts plus undirected equivalence edges.

Definition (Manual2Skill / IKEA-Manual): leaves are parts; every inner node joins disjoint, non-empty children
(at least two) whose union is the node; the root is the whole item. Equivalence edges join parts of identical
shape (interchangeable). A tree is written as nested lists of part ids, e.g. ``[[0, 1, 2], 3]``; the outermost
list is the finished item.

Everything here is pure Python / numpy and free of ROS.
"""
from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence, Union

import numpy as np

log = logging.getLogger(__name__)

# A nested tree as written: a part id, or a list of nested trees.
Nested = Union[int, list]
# Canonical (hashable) form of a tree: a part id or a sorted tuple of canonical children.
Canon = Union[int, tuple]


class TreeError(ValueError):
    """A nested list that is not a valid assembly tree; the message says exactly what is wrong."""


# ----------------------------------------------------------------------------------------------------------------
# Node helpers on nested lists (work on invalid trees too: metrics score what a model wrote).
# ----------------------------------------------------------------------------------------------------------------

def leaves(node: Nested) -> list[int]:
    """Part ids beneath a node in written order (duplicates kept)."""
    if not isinstance(node, list):
        return [node]
    out: list[int] = []
    for c in node:
        out.extend(leaves(c))
    return out


def inner_nodes(node: Nested) -> list[list]:
    """Every list (non-leaf node) of a nested tree, pre-order."""
    if not isinstance(node, list):
        return []
    out = [node]
    for c in node:
        out.extend(inner_nodes(c))
    return out


def node_sets(node: Nested) -> list[frozenset[int]]:
    """The part set of every non-leaf node, pre-order (the unit the IKEA-Manual metric counts)."""
    return [frozenset(leaves(n)) for n in inner_nodes(node)]


def canonical(node: Nested) -> Canon:
    """Order-free form: children sorted, so two trees with the same structure compare equal."""
    if not isinstance(node, list):
        return int(node)
    kids = [canonical(c) for c in node]
    return tuple(sorted(kids, key=_canon_key))


def _canon_key(c: Canon) -> tuple:
    # Leaves before subtrees, then by content; a string key keeps mixed int/tuple comparisons total.
    return (0, c, "") if isinstance(c, int) else (1, -1, repr(c))


def to_nested(c: Canon) -> Nested:
    """Canonical form back to nested lists."""
    return c if isinstance(c, int) else [to_nested(k) for k in c]


def relabel(node: Nested, mapping: Mapping[int, int]) -> Nested:
    """Apply a part-id mapping to every leaf."""
    if not isinstance(node, list):
        return mapping.get(node, node)
    return [relabel(c, mapping) for c in node]


def collapse_wrappers(node: Nested) -> Nested:
    """Remove single-child lists (``[[0, 1]]`` -> ``[0, 1]``, ``[3]`` -> ``3``): they join nothing."""
    if not isinstance(node, list):
        return node
    kids = [collapse_wrappers(c) for c in node]
    if len(kids) == 1:
        return kids[0]
    return kids


# ----------------------------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------------------------

def _path(path: Sequence[int]) -> str:
    return "root" + "".join(f"[{i}]" for i in path)


def validation_errors(obj: Any, part_ids: Iterable[int] | int) -> list[str]:
    """Everything wrong with ``obj`` as an assembly tree over ``part_ids`` (``int n`` means ``0..n-1``).

    Empty list = valid. Messages are stable (tests and the re-ask loop quote them).
    """
    ids = set(range(part_ids)) if isinstance(part_ids, int) else set(int(p) for p in part_ids)
    errors: list[str] = []
    seen: dict[int, str] = {}

    def walk(n: Any, path: tuple[int, ...]) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, list)):
            errors.append(f"{_path(path)}: {n!r} is neither a part id nor a list")
            return
        if isinstance(n, int):
            if n not in ids:
                lo, hi = (min(ids), max(ids)) if ids else (0, -1)
                errors.append(f"{_path(path)}: part {n} is out of range {lo}..{hi}")
            elif n in seen:
                errors.append(f"part {n} appears twice ({seen[n]} and {_path(path)})")
            else:
                seen[n] = _path(path)
            return
        if len(n) == 0:
            errors.append(f"{_path(path)}: empty node")
            return
        if len(n) == 1:
            errors.append(f"{_path(path)}: node with a single child {n!r} joins nothing")
        for i, c in enumerate(n):
            walk(c, path + (i,))

    if not isinstance(obj, list):
        errors.append(f"the tree must be a list of parts and subassemblies, got {type(obj).__name__} {obj!r}")
        return errors
    walk(obj, ())
    missing = sorted(ids - set(seen))
    if missing:
        errors.append(f"parts missing from the tree: {missing}")
    return errors


def validate(obj: Any, part_ids: Iterable[int] | int) -> None:
    """Raise TreeError with every problem joined, or return silently."""
    errs = validation_errors(obj, part_ids)
    if errs:
        raise TreeError("; ".join(errs))


# ----------------------------------------------------------------------------------------------------------------
# Equivalence
# ----------------------------------------------------------------------------------------------------------------

def _union_find_groups(items: Iterable[int], pairs: Iterable[tuple[int, int]]) -> list[list[int]]:
    parent: dict[int, int] = {i: i for i in items}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in pairs:
        parent.setdefault(a, a)
        parent.setdefault(b, b)
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = defaultdict(list)
    for i in parent:
        groups[find(i)].append(i)
    return sorted(sorted(g) for g in groups.values())


def equivalence_from_relation(relation: Mapping[str, Sequence[str]], n_parts: int) -> list[list[int]]:
    """Groups of interchangeable parts from IKEA-Manual's ``geometric_equivalence_relation``.

    Keys are a part id or a comma-joined subassembly; only single-part keys relate parts (in the data every
    subassembly key maps to itself only). Parts the relation omits are their own group. Groups of one are kept so
    that every part has a group.
    """
    pairs: list[tuple[int, int]] = []
    for key, vals in relation.items():
        if "," in str(key):
            continue
        a = int(key)
        for v in vals:
            if "," not in str(v):
                pairs.append((a, int(v)))
    return _union_find_groups(range(n_parts), pairs)


def equivalence_from_names(names: Mapping[int, str]) -> list[list[int]]:
    """Stage I: parts given the same name (case and spacing ignored) are candidate equivalents."""
    by_name: dict[str, list[int]] = defaultdict(list)
    for pid, nm in names.items():
        by_name[" ".join(str(nm).lower().split())].append(int(pid))
    pairs = [(g[0], x) for g in by_name.values() for x in g[1:]]
    return _union_find_groups(names.keys(), pairs)


def equivalence_from_descriptors(descriptors: Mapping[int, np.ndarray | None], rtol: float = 0.02) -> list[list[int]]:
    """Parts whose shape descriptors agree within ``rtol`` (relative, per component) are equivalent.

    A part without a descriptor (mesh absent) is only equivalent to itself.
    """
    ids = sorted(descriptors)
    pairs = []
    for i, a in enumerate(ids):
        da = descriptors[a]
        if da is None:
            continue
        for b in ids[i + 1:]:
            db = descriptors[b]
            if db is None:
                continue
            scale = np.maximum(np.abs(da), np.abs(db)) + 1e-9
            if np.all(np.abs(da - db) <= rtol * scale):
                pairs.append((a, b))
    return _union_find_groups(ids, pairs)


def colour_map(groups: Iterable[Iterable[int]]) -> dict[int, int]:
    """Part id -> group index (the 'colour' that relabelling must preserve)."""
    out: dict[int, int] = {}
    for gi, g in enumerate(sorted(sorted(int(x) for x in g) for g in groups)):
        for p in g:
            out[p] = gi
    return out


# ----------------------------------------------------------------------------------------------------------------
# The graph type
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Step:
    """One assembly step: join ``children`` (each a sorted list of part ids) into ``parts``."""

    id: int
    children: tuple[tuple[int, ...], ...]
    parts: tuple[int, ...]
    height: int  # 1 + max child height (leaves 0): steps of equal height never depend on one another

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "children": [list(c) for c in self.children], "parts": list(self.parts)}


@dataclass
class AssemblyGraph:
    """A validated assembly tree over ``part_ids`` with equivalence groups."""

    tree: Nested
    part_ids: tuple[int, ...]
    equivalence: list[list[int]] = field(default_factory=list)

    @classmethod
    def from_nested(cls, obj: Any, part_ids: Iterable[int] | int,
                    equivalence: Iterable[Iterable[int]] | None = None) -> "AssemblyGraph":
        """Validate and build; raises TreeError naming every problem."""
        ids = tuple(range(part_ids)) if isinstance(part_ids, int) else tuple(sorted(int(p) for p in part_ids))
        validate(obj, ids)
        groups = [sorted(int(x) for x in g) for g in (equivalence or [])]
        known = {p for g in groups for p in g}
        bad = sorted(known - set(ids))
        if bad:
            raise TreeError(f"equivalence names unknown parts {bad}")
        groups += [[p] for p in ids if p not in known]
        return cls(tree=obj, part_ids=ids, equivalence=sorted(groups))

    # -- structure ---------------------------------------------------------------------------------------------
    def canonical(self) -> Canon:
        return canonical(self.tree)

    def node_sets(self) -> list[frozenset[int]]:
        return node_sets(self.tree)

    def steps(self) -> list[Step]:
        """A feasible order: children before parents; deterministic (by height, then smallest part id)."""
        raw: list[tuple[int, tuple[int, ...], tuple[tuple[int, ...], ...]]] = []

        def walk(n: Nested) -> int:
            if not isinstance(n, list):
                return 0
            h = 1 + max(walk(c) for c in n)
            kids = tuple(sorted((tuple(sorted(leaves(c))) for c in n), key=lambda t: (len(t) > 1, t)))
            raw.append((h, tuple(sorted(leaves(n))), kids))
            return h

        walk(self.tree)
        raw.sort(key=lambda r: (r[0], r[1]))
        return [Step(id=i, children=k, parts=p, height=h) for i, (h, p, k) in enumerate(raw)]

    def parallel_groups(self) -> list[list[int]]:
        """Step ids that may run at once: all steps of one height (their inputs are ready, their parts disjoint)."""
        groups: dict[int, list[int]] = defaultdict(list)
        for s in self.steps():
            groups[s.height].append(s.id)
        return [groups[h] for h in sorted(groups)]

    def equivalent_pairs(self) -> list[tuple[int, int]]:
        """Undirected equivalence edges (each pair once, smaller id first)."""
        return [(g[i], g[j]) for g in self.equivalence for i in range(len(g)) for j in range(i + 1, len(g))]

    def to_json(self) -> dict[str, Any]:
        steps = self.steps()
        return {
            "tree": self.tree,
            "equivalence": [g for g in self.equivalence if len(g) > 1],
            "steps": [s.to_json() for s in steps],
            "parallel_groups": self.parallel_groups(),
        }


def tree_from_node_sets(sets: Iterable[Iterable[int]], part_ids: Iterable[int]) -> Nested:
    """The tree whose inner nodes are exactly ``sets`` plus the root (every part); sets must be laminar."""
    ids = sorted(int(p) for p in part_ids)
    root = frozenset(ids)
    fam = {frozenset(int(x) for x in s) for s in sets} | {root}
    fam = {s for s in fam if len(s) > 1}
    for s in fam:
        if not s <= root:
            raise TreeError(f"subassembly {sorted(s)} names parts outside the item: {sorted(s - root)}")
    order = sorted(fam, key=len)
    for i, a in enumerate(order):
        for b in order[i + 1:]:
            if a & b and not a <= b:
                raise TreeError(f"subassemblies {sorted(a)} and {sorted(b)} overlap without one containing the other")

    def build(node: frozenset[int]) -> Nested:
        inside = [s for s in fam if s < node]
        maximal = [s for s in inside if not any(s < t for t in inside)]
        covered = frozenset().union(*maximal) if maximal else frozenset()
        kids: list[Nested] = [build(s) for s in sorted(maximal, key=min)]
        kids += sorted(node - covered)
        return sorted(kids, key=lambda k: min(leaves(k)))

    return build(root)


def tree_from_steps(steps: Sequence[Sequence[Sequence[int]]], part_ids: Iterable[int]) -> Nested:
    """Nested tree from manual step annotations (IKEA-Manual ``steps[*].parts``).

    Each step lists what it shows as part-id sets: a single part or a subassembly. One manual step may hold
    several separate joins (IKEA-Manual does this), so a step's inputs are not one node; the subassemblies are
    the multi-part sets that steps name, and the root is the whole item. Raises TreeError when the named sets
    overlap without nesting or name unknown parts.
    """
    sets = [comp for step in steps for comp in step if len(set(comp)) > 1]
    return tree_from_node_sets(sets, part_ids)
