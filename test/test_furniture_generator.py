"""Generated furniture: watertight parts, truly identical equivalents, valid trees, a true contact graph."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from m2s_ros.core.furniture.generator import FAMILIES, demo_stool, generate_item
from m2s_ros.core.furniture.item import Item, ikea_manual_root, load_item, validate_tree, write_item

SEEDS = range(4)


def _rigid_residual(A: np.ndarray, B: np.ndarray) -> float:
    """Max residual of the best rigid map A -> B (corresponding rows), Kabsch."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    return float(np.abs((A - ca) @ R.T + cb - B).max())


def _touch(ma, mb, tol: float = 2e-4) -> bool:
    """Convex parts touch iff their half-space sets, each grown by tol, intersect (an LP feasibility check)."""
    def hs(m):
        return m.face_normals, np.einsum("ij,ij->i", m.face_normals, m.triangles[:, 0])
    na, da = hs(ma)
    nb, db = hs(mb)
    r = linprog(np.zeros(3), A_ub=np.vstack([na, nb]), b_ub=np.concatenate([da, db]) + tol,
                bounds=[(None, None)] * 3, method="highs")
    return r.status == 0


@pytest.mark.parametrize("family", FAMILIES)
def test_items_are_valid(family: str) -> None:
    for seed in SEEDS:
        it = generate_item(family, seed)
        assert it.validate() == [], (family, seed)
        assert 4 <= it.parts_ct <= 20
        for m in it.meshes:
            assert m.is_watertight and m.volume > 0
            ext = np.sort(m.extents)
            assert 0.010 <= ext[0] <= 0.050, "thinnest side graspable by an 85 mm gripper"
        # equivalent parts: same faces, vertices a rigid motion apart
        for g in it.equivalence_groups():
            for j in g[1:]:
                a, b = it.meshes[g[0]], it.meshes[j]
                assert np.array_equal(a.faces, b.faces)
                assert _rigid_residual(a.vertices, b.vertices) < 1e-9
        # a real variety of equivalences: legs, slats, boards come in identical sets
        assert len(it.equivalence_groups()) < it.parts_ct
        assert min(m.bounds[0, 2] for m in it.meshes) == pytest.approx(0.0, abs=1e-9), "stands on z = 0"


@pytest.mark.parametrize("family", FAMILIES)
def test_contact_graph_matches_geometry(family: str) -> None:
    it = generate_item(family, 5)
    listed = set(it.connections)
    for a in range(it.parts_ct):
        for b in range(a + 1, it.parts_ct):
            assert _touch(it.meshes[a], it.meshes[b]) == ((a, b) in listed), (it.part_names[a], it.part_names[b])


def test_trees_have_subassemblies_and_valid_steps() -> None:
    nested = 0
    for family in FAMILIES:
        for seed in SEEDS:
            it = generate_item(family, seed)
            steps = it.tree_steps()
            nested += len(steps) > 1
            seen: set[int] = set()
            for comps in steps:
                flat = [p for c in comps for p in c]
                assert len(flat) == len(set(flat)), "children disjoint"
                assert len(comps) >= 2
                seen.update(flat)
            assert seen == set(range(it.parts_ct))
            # every step joins components that touch each other (a connected result)
            g = it.contact_graph()
            import networkx as nx
            for comps in steps:
                assert nx.is_connected(g.subgraph([p for c in comps for p in c]))
    assert nested >= 0.8 * len(FAMILIES) * len(SEEDS)


def test_validate_tree_catches_errors() -> None:
    assert validate_tree([[0, 1], 2], 3) == []
    assert validate_tree([[0, 1], 1], 3)
    assert validate_tree([[0, []], 1], 2)
    assert validate_tree([0, "1"], 2)


def test_generation_is_deterministic_and_varied() -> None:
    a, b = generate_item("chair", 7), generate_item("chair", 7)
    assert all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a.meshes, b.meshes))
    sizes = {round(float(generate_item("table", s).meshes[-1].extents.max()), 3) for s in range(6)}
    assert len(sizes) >= 4


def test_write_load_round_trip(tmp_path) -> None:
    it = generate_item("bench", 2)
    write_item(it, tmp_path / "bench")
    assert (tmp_path / "bench" / "parts" / "00.obj").exists()
    back = load_item(tmp_path / "bench")
    assert isinstance(back, Item)
    assert back.parts_ct == it.parts_ct and back.family == "bench" and back.up_axis == "z"
    assert back.assembly_tree == it.assembly_tree
    assert back.equivalence == it.equivalence
    assert sorted(map(tuple, back.connections)) == sorted(it.connections)
    assert back.part_names == it.part_names
    for m, n in zip(it.meshes, back.meshes):
        assert np.array_equal(m.faces, n.faces)
        assert np.abs(m.vertices - n.vertices).max() < 1e-6
    assert back.geometric_equivalence_relation() == it.geometric_equivalence_relation()


def test_demo_stool() -> None:
    s = demo_stool()
    assert s.parts_ct == 5 and s.assembly_tree == [[0, 1, 2], 3, 4] and s.validate() == []
    assert s.part_names[0] == "seat" and len(set(s.equivalence[1:])) == 1
    s7 = demo_stool(stretchers=True)
    assert s7.parts_ct == 7 and s7.validate() == [] and s7.assembly_tree == [[1, 4, 5], [2, 3, 6], 0]
    assert s7.equivalence[5] == s7.equivalence[6]


@pytest.mark.skipif(not (ikea_manual_root() / "main_data.json").exists(), reason="IKEA-Manual not present")
def test_ikea_manual_items_load() -> None:
    it = load_item("ikea:Chair/ekenas", allow_missing=True)
    assert it.up_axis == "y" and it.family == "chair"
    assert it.equivalence[0] == it.equivalence[1] == it.equivalence[2] == it.equivalence[3] != it.equivalence[4]
    agam = load_item("Chair/agam")
    assert agam.validate() == [] and agam.parts_ct == 10
    assert len(set(agam.equivalence)) == 2  # '0,1,2,3,4,6,7,8,9' is one group, '5' another
    with pytest.raises(FileNotFoundError):
        load_item("Table/applaro")  # has a missing mesh
