"""Object-centric assembly (m2s-eval overall): success with ground-truth poses, and each failure reason."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from m2s_ros.core.assembly.object_centric import Scene, Thresholds, chamfer, grid_layout, item_to_world
from m2s_ros.core.furniture.item import Item, ikea_manual_root


def _box(extents, centre) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_translation(centre)
    return m


def _seat_item(extra: str = "") -> Item:
    """Seat (0) on a central column (2), a back plank (1) standing on the seat's rear edge; z up, metres."""
    seat = _box((0.4, 0.4, 0.02), (0, 0, 0.41))
    back = _box((0.02, 0.3, 0.3), (0.19, 0, 0.57))
    column = _box((0.05, 0.05, 0.4), (0, 0, 0.2))
    meshes = [seat, back, column]
    tree: list = [[0, 2], 1]
    conns = [(0, 1), (0, 2)]
    if extra == "cage":
        # A closed hollow box (3) on the seat around a small cube (4) held in its middle: the cube's target is
        # free, but every way in crosses the cage's walls (the cube touches nothing: the cage is no mate of it).
        walls = [_box((0.14, 0.14, 0.005), (-0.1, 0, 0.4225)), _box((0.14, 0.14, 0.005), (-0.1, 0, 0.5575)),
                 _box((0.005, 0.14, 0.14), (-0.1675, 0, 0.49)), _box((0.005, 0.14, 0.14), (-0.0325, 0, 0.49)),
                 _box((0.14, 0.005, 0.14), (-0.1, 0.0675, 0.49)), _box((0.14, 0.005, 0.14), (-0.1, -0.0675, 0.49))]
        cage = trimesh.util.concatenate(walls)
        cube = _box((0.04, 0.04, 0.04), (-0.1, 0, 0.49))  # 4.25 cm inside every wall
        meshes += [cage, cube]
        tree = [[[0, 2], 1, 3], 4]
        conns += [(0, 3)]
    n = len(meshes)
    return Item(name="test_seat", family="chair", meshes=meshes, assembly_tree=tree, equivalence=list(range(n)),
                connections=conns, up_axis="z")


def _run(scene: Scene, item: Item, estimator_for=None):
    from m2s_ros.core.graph.tree import AssemblyGraph

    g = AssemblyGraph.from_nested(item.assembly_tree, item.parts_ct)
    outs = []
    for s in g.steps():
        est = estimator_for(s) if estimator_for else scene.gt_estimator()
        o = scene.run_step([list(c) for c in s.children], est)
        outs.append(o)
        if not o.ok:
            break
    return outs


def _shifted(scene: Scene, part: int, delta) -> callable:
    """Ground truth, except that the component holding `part` is displaced by `delta` (item frame, metres)."""
    gt = scene.gt_estimator()

    def est(image, clouds, equiv):
        Tc, Tb = gt(image, clouds, equiv)
        for i, c in enumerate(clouds):
            pts = np.asarray(scene.points[part])
            # identify the component by its cloud: the part's own samples sit in it (body frame = mesh frame here)
            if len(c) == len(pts) and np.allclose(c, pts):
                Tc[i] = Tc[i].copy()
                Tc[i][:3, 3] += delta
        return Tc, Tb

    return est


def test_layout_and_world_frame():
    item = _seat_item()
    T = item_to_world(item)
    layout = grid_layout(item, T)
    V = np.concatenate([trimesh.transform_points(item.meshes[p].vertices, layout[p]) for p in layout])
    assert V[:, 2].min() == pytest.approx(0.002, abs=1e-9)
    # parts are apart: no two cells' parts overlap in x-y
    boxes = [trimesh.transform_points(item.meshes[p].vertices, layout[p]) for p in layout]
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            sep = (a[:, :2].min(0) > b[:, :2].max(0)) | (b[:, :2].min(0) > a[:, :2].max(0))
            assert sep.any()
    assert chamfer(V, V) == 0.0


def test_ground_truth_poses_assemble_the_item():
    item = _seat_item()
    scene = Scene(item, Thresholds(time_limit=1.0))
    outs = _run(scene, item)
    assert [o.ok for o in outs] == [True, True], [o.failure for o in outs]
    # every part now shares the base's mesh frame: the item is assembled
    T0 = scene.pose[0]
    for p in range(item.parts_ct):
        assert np.allclose(scene.pose[p], T0, atol=1e-6)
    assert scene.comp_of[0] == (0, 1, 2)


def test_all_at_once_nearest_next_with_ground_truth():
    item = _seat_item()
    scene = Scene(item, Thresholds(time_limit=1.0))
    o, done = scene.run_all_at_once(scene.gt_estimator())
    assert o.ok and done == 2, o.failure


def test_pose_far_off_is_too_far():
    item = _seat_item()
    scene = Scene(item, Thresholds(time_limit=1.0))
    outs = _run(scene, item, lambda s: _shifted(scene, 1, [0.0, 0.12, 0.0]))
    assert outs[-1].failure is not None and outs[-1].failure.reason == "too_far"
    assert outs[-1].failure.component == (1,)
    assert "Chamfer" in outs[-1].failure.message


def test_floating_component_floats():
    item = _seat_item()
    scene = Scene(item, Thresholds(time_limit=1.0))
    # 1.5 cm above the seat: within the Chamfer tolerance (2 cm) but touching nothing (gap > 5 mm)
    outs = _run(scene, item, lambda s: _shifted(scene, 1, [0.0, 0.0, 0.015]))
    f = outs[-1].failure
    assert f is not None and f.reason == "floats", f
    assert f.component == (1,)


def test_blocked_path_is_no_path():
    item = _seat_item("cage")
    scene = Scene(item, Thresholds(time_limit=0.3))
    outs = _run(scene, item)
    assert all(o.ok for o in outs[:-1]), [o.failure for o in outs]
    f = outs[-1].failure
    assert f is not None and f.reason == "no_path", f
    assert f.component == (4,)


@pytest.mark.skipif(not (ikea_manual_root() / "main_data.json").exists(), reason="IKEA-Manual not present")
def test_cli_one_ikea_item_ground_truth(capsys):
    from m2s_ros.evaluation.overall_eval import main

    assert main(["--items", "1", "--rows", "ann-gt", "--json", "--no-progress"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    out = json.loads(last)
    row = out["rows"][0]
    assert row["graph"] == "annotated" and row["poses"] == "ground_truth"
    assert set(row["per_category"]) == {"Bench", "Chair", "Table", "Misc"}
    assert row["average"] == 1.0
