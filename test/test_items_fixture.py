"""The paper's four items in the cell: board racks (sim, planning scene, perception) and the fixed items' builders.

Boards are presented standing in a rack and grasped along the thin top edge, about 3 cm below it, aligned with the
board's bounding box (Manual2Skill: "for flat and thin-shaped components, we use fixtures or staging platforms").
"""
from __future__ import annotations

import numpy as np
import pytest

from m2s_ros.core.assembly.prepare import draw_layout, layout_base
from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.furniture import generator
from m2s_ros.core.geometry import transform_points
from m2s_ros.core.planning.grasps import box_shape, grasp_candidates
from m2s_ros.core.sim.layout import board_in_rack, is_board, rack_slots, random_layout, upright_rotations


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return CellConfig.load()


@pytest.fixture(scope="module")
def items() -> dict[str, object]:
    return {n: generator.generate_item(n, 0) for n in ("variera", "knagglig", "sundvik")}


def _layout(item, cell, seed=100):
    meshes = {f"p{i}": m for i, m in enumerate(item.meshes)}
    return meshes, draw_layout(item, cell, seed)


def test_racks_are_in_the_config_and_within_reach(cell):
    assert cell.racks, "config/cell.yaml has no board racks"
    assert cell.parts_table is not None
    cx, cy, sx, sy, _ = cell.parts_table
    half = cell.table_size[:2] / 2
    lo, hi = cell.loose_area[:2], cell.loose_area[2:]
    assert abs(cy) - sy / 2 == pytest.approx(half[1])  # the parts table adjoins the table's long side
    for T, ext in cell.fixture_boxes():
        corners = transform_points(T, np.array([[sx_, sy_, 0] for sx_ in (-.5, .5) for sy_ in (-.5, .5)]) * ext)
        on_table = np.all(np.abs(corners[:, :2]) <= half + 1e-9, axis=1)
        on_parts_table = np.all(np.abs(corners[:, :2] - [cx, cy]) <= np.array([sx, sy]) / 2 + 1e-9, axis=1)
        assert np.all(on_table | on_parts_table)  # a rack stands on the tables
        # clear of the loose-parts area, so a part laid out there never lands on a rack
        assert np.all(corners[:, 1] > hi[1]) or np.all(corners[:, 1] < lo[1])
    for _, _, T_slot, _ in rack_slots(cell):
        near = min(np.linalg.norm(T_slot[:2, 3] - a.base[:2, 3]) for a in cell.arms.values())
        assert near <= 0.62  # the slot's centre within the nearer arm's reach


def test_fixture_boards_are_grasped_along_their_edge(cell, items):
    """A shelf side standing in a rack: taken from above on its thin top edge, 3 cm below it, closing across its
    thickness, the fingers on the bounding box's axes."""
    side = items["variera"].meshes[1]
    _, _, T_slot, width = rack_slots(cell)[0]
    _, _, ext, _ = box_shape(np.asarray(side.vertices))
    T = board_in_rack(side, T_slot, upright_rotations(side)[0])
    pts = transform_points(T, np.asarray(side.vertices))
    top = pts[:, 2].max()
    assert pts[:, 2].min() == pytest.approx(T_slot[2, 3], abs=2e-3)  # stands on the rack's plate
    assert np.ptp(pts[:, 1]) == pytest.approx(ext[2], abs=1e-3)  # thin axis across the slot
    assert ext[2] < width
    g = grasp_candidates(pts)[0]
    assert g.kind == "board_edge"
    np.testing.assert_allclose(g.approach, [0, 0, -1], atol=1e-6)  # from above
    assert g.T_world_tool[2, 3] == pytest.approx(top - 0.03, abs=1e-3)  # 3 cm below the top edge
    assert abs(g.T_world_tool[:3, 1] @ T_slot[:3, 1]) == pytest.approx(1.0, abs=1e-6)  # closing across it
    assert g.width == pytest.approx(ext[2], abs=1e-3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    assert np.all(g.T_world_tool[:2, 3] >= lo[:2] - 1e-6) and np.all(g.T_world_tool[:2, 3] <= hi[:2] + 1e-6)


def test_odd_shaped_board_uses_its_bounding_box(items):
    """The SUNDVIK side frame is no rectangle: PCA axes lean against its outline, the bounding box does not."""
    frame = np.asarray(items["sundvik"].meshes[1].vertices)
    _, _, ext, _ = box_shape(frame)
    assert ext[0] == pytest.approx(0.56, abs=0.01)  # its length is the chair's height
    assert ext[2] < 0.04


def test_every_board_of_the_items_gets_a_slot_and_stays_there(cell, items):
    """The box's six boards fill six slots; in the simulator they stand still where they were put."""
    from m2s_ros.core.furniture.item import write_item
    from m2s_ros.core.sim.world import CellWorld

    item = items["knagglig"]
    meshes, lay = _layout(item, cell)
    slots = rack_slots(cell)
    boards = [p for p, m in meshes.items() if is_board(m) and p != "p0"]
    assert len(boards) == 6
    stops = {r.name: r.stop_x() for r in cell.racks}
    for pid in boards:
        local = [transform_points(np.linalg.inv(s[2]), transform_points(lay[pid], np.asarray(meshes[pid].vertices)))
                 for s in slots]
        k = int(np.argmin([abs(q[:, 1].mean()) + abs(q[:, 0].mean()) for q in local]))
        q, rack = local[k], slots[k][0]
        assert abs(q[:, 1].mean()) < 0.005, f"{pid} is not in a slot"
        # against the rack's end stop, the board's end 0.5 mm from it
        end = q[:, 0].max() if stops[rack] > 0 else q[:, 0].min()
        assert end == pytest.approx(stops[rack] - np.sign(stops[rack]) * 0.0005, abs=1e-4)
    import tempfile
    from pathlib import Path

    folder = Path(tempfile.mkdtemp(prefix="m2s_items_"))
    write_item(item, folder)
    with CellWorld(cell) as w:
        assert len(w.fixture_uids) == len(cell.fixture_boxes())
        for pid, T in lay.items():
            w.spawn_part(pid, folder / "parts" / f"{int(pid[1:]):02d}.obj", T)
        w.step(240)
        for pid in boards:
            T1 = w.part_pose(pid)
            assert np.linalg.norm(T1[:3, 3] - lay[pid][:3, 3]) < 0.01
        _, _, seg, _ = w.render_camera(noise=False)
        fixture_pixels = np.isin(seg, [-1]).sum()
        assert fixture_pixels > 0 and seg.max() < len(lay)  # racks are not parts: segmentation -1


def test_perception_sees_rack_boards_not_the_rack(cell, items):
    """Registration in the cell's camera: the shelf's sides standing in the racks are identified, the racks
    themselves are neither parts nor unknown objects."""
    from m2s_ros.core.furniture.item import write_item
    from m2s_ros.core.perception.identify import Identifier
    from m2s_ros.core.perception.scenes import item_bodies
    from m2s_ros.core.perception.segment import params_for_cell
    from m2s_ros.core.sim.world import CellWorld
    import tempfile
    from pathlib import Path

    item = items["variera"]
    meshes, lay = _layout(item, cell)
    folder = Path(tempfile.mkdtemp(prefix="m2s_items_"))
    write_item(item, folder)
    ident = Identifier(segment_params=params_for_cell(cell))
    specs = item_bodies(item, folder / "bodies")
    ident.set_bodies(specs)
    with CellWorld(cell) as w:
        for pid, T in lay.items():
            w.spawn_part(pid, folder / "parts" / f"{int(pid[1:]):02d}.obj", T)
        for arm, a in w.arms.items():  # turned away, as the executive does for a capture
            w.set_joints(arm, cell.raw["arms"][arm]["clear"])
        w.step(120)
        truth = w.part_poses()
        _, depth, _, K = w.render_camera(noise=True)
    res = ident.detect(depth, K, cell.camera.pose_world())
    # an arm's upper links may show as an unknown object; nothing may be left over at a rack
    lo = np.min([T[:3, 3] - ext / 2 for T, ext in cell.fixture_boxes()], axis=0)
    hi = np.max([T[:3, 3] + ext / 2 for T, ext in cell.fixture_boxes()], axis=0)
    for u in res.unknown:
        c = u.points.mean(axis=0)
        assert not (np.all(c[:2] >= lo[:2] - 0.05) and np.all(c[:2] <= hi[:2] + 0.05)), u.to_json()
    found = {d.body.id for d in res.detections if d.body is not None}
    assert found == {s["id"] for s in specs}
    from scipy.spatial import cKDTree

    for d in res.detections:
        part = int(d.body.id)
        est = transform_points(d.T_world_body, np.asarray(item.meshes[part].vertices))
        # equal sides may swap identities, and a board's flips map its corners onto its corners: every estimated
        # corner near a true corner of a part of the same shape. The racks localise the standing sides (measured
        # 1-3 mm, against 3-4 mm from registration alone)
        err = min(cKDTree(transform_points(truth[f"p{q}"], np.asarray(item.meshes[q].vertices))).query(est)[0].max()
                  for q in range(item.parts_ct) if item.equivalence[q] == item.equivalence[part])
        assert err < 0.01, (d.body.id, err)  # the farthest corner (the bottom board half hidden: 8.6 mm)


def test_fixed_items_have_the_real_sizes(items):
    """Sizes from the real products (docs/items.md), every item valid and its boards all rack-sized."""
    sizes = {"variera": (0.32, 0.28, 0.16), "knagglig": (0.46, 0.31, 0.25)}
    for name, item in items.items():
        assert item.validate() == [], name
        v = np.vstack([m.vertices for m in item.meshes])
        ext = np.ptp(v, axis=0)
        assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        if name in sizes:
            np.testing.assert_allclose(ext, sizes[name], atol=1e-6)
    assert np.ptp(np.vstack([m.vertices for m in items["sundvik"].meshes])[:, 2]) == pytest.approx(0.56)
    assert items["sundvik"].parts_ct == 6 and items["knagglig"].parts_ct == 7 and items["variera"].parts_ct == 3
    with pytest.raises(ValueError):
        generator.generate_item("variera", 1)


@pytest.mark.parametrize("rise, snapped", [(0.0, True), (0.033, True), (0.1, False)])
def test_a_board_registered_up_its_own_plane_is_set_on_the_rack_plate(cell, items, rise, snapped):
    """Registration of a board seen face-on slides up its plane (the fins hide its bottom edge; the shelf job's side
    was registered 33 mm high and the gripper closed above it). Standing in a slot it rests on the plate."""
    from m2s_ros.core.mesh import sample_surface
    from m2s_ros.core.perception.fixtures import slots_of_cell, snap_to_slot

    side = items["variera"].meshes[1]
    slot = slots_of_cell(cell)[0]
    T_true = board_in_rack(side, slot.T_world_slot, upright_rotations(side)[0])
    pts = sample_surface(side, 3000, seed=0)[0]
    seen = transform_points(T_true, pts)
    seen = seen[seen[:, 2] > slot.T_world_slot[2, 3] + 0.04]  # above the fins
    T_reg = T_true.copy()
    T_reg[2, 3] += rise
    T = snap_to_slot(T_reg, pts, seen, slots_of_cell(cell))
    if not snapped:
        assert T is None
        return
    assert T is not None
    err = transform_points(T, pts) - transform_points(T_true, pts)
    assert np.abs(err).max() < 1e-3


def test_a_board_registered_along_its_slot_stands_against_the_end_stop(cell, items):
    """The built box hides the slats' inner ends from the camera, and registration slid one 45 mm along its slot
    (past the stop, where no board can be); the rack's end stop fixes it there."""
    from m2s_ros.core.mesh import sample_surface
    from m2s_ros.core.perception.fixtures import slots_of_cell, snap_to_slot

    slat = items["knagglig"].meshes[3]
    slots = slots_of_cell(cell)
    slot = next(s for s in slots if s.stop_x is not None)
    T_true = board_in_rack(slat, slot.T_world_slot, upright_rotations(slat)[0], stop_x=slot.stop_x)
    pts = sample_surface(slat, 3000, seed=0)[0]
    along = slot.T_world_slot[:3, 0] * np.sign(slot.stop_x)
    for slide in (-0.045, 0.045):  # inwards, and through the stop
        T_reg = T_true.copy()
        T_reg[:3, 3] += slide * along
        T = snap_to_slot(T_reg, pts, transform_points(T_true, pts), slots)
        assert T is not None
        assert np.abs(transform_points(T, pts) - transform_points(T_true, pts)).max() < 1e-3
    # far from the stop the registration's place along the slot stands (no stop holds it there)
    T_reg = T_true.copy()
    T_reg[:3, 3] -= 0.1 * along
    T = snap_to_slot(T_reg, pts, transform_points(T_reg, pts), slots)
    assert T is not None and abs(float((T[:3, 3] - T_true[:3, 3]) @ along)) == pytest.approx(0.1, abs=2e-3)


def test_a_board_sliding_along_its_gripped_edge_is_still_held(cell, items):
    """A board taken on its top edge that sits 20 mm along that edge from where the pick meant is held as firmly
    (placed from where it is seen); the same move across the edge, or down it, loosens the hold."""
    from m2s_ros.core.planning.grasps import loosening_shift

    side = items["variera"].meshes[1]
    _, _, T_slot, _ = rack_slots(cell)[0]
    pts = transform_points(board_in_rack(side, T_slot, upright_rotations(side)[0]), np.asarray(side.vertices))
    g = grasp_candidates(pts)[0]
    edge, across, up = g.T_world_tool[:3, 0], g.T_world_tool[:3, 1], -g.T_world_tool[:3, 2]
    assert abs(edge @ (pts[pts[:, 0].argmax()] - pts[pts[:, 0].argmin()])) > 0.2  # x runs along the long edge
    assert loosening_shift(0.02 * edge, g.T_world_tool, g.kind) == pytest.approx(0.0, abs=1e-9)
    assert loosening_shift(0.02 * up, g.T_world_tool, g.kind) == pytest.approx(0.02)
    assert loosening_shift(0.02 * across + 0.02 * edge, g.T_world_tool, g.kind) == pytest.approx(0.02)
    assert loosening_shift(0.02 * edge, g.T_world_tool, "stick_top") == pytest.approx(0.02)  # a leg may fall


def test_a_board_on_a_rack_plate_is_not_taken_for_floating(cell, items, tmp_path):
    """The box with one end panel built onto its bottom, the other in its rack: a board standing on the rack's plate
    (1 cm up) was scored as floating, the bottom board's model took the rack panel's cluster and the panel's model
    lay down on the bottom board (429 mm off). Every part is found where it is."""
    from scipy.spatial import cKDTree

    from m2s_ros.core.furniture.item import write_item
    from m2s_ros.core.perception.identify import Identifier
    from m2s_ros.core.perception.scenes import item_bodies
    from m2s_ros.core.perception.segment import params_for_cell
    from m2s_ros.core.sim.world import CellWorld

    item = items["knagglig"]
    meshes = {f"p{i}": m for i, m in enumerate(item.meshes)}
    lay = random_layout(meshes, cell, seed=3, base_part="p0")
    lay["p2"] = lay["p0"]  # fastened on the bottom (the parts share the item's frame)
    write_item(item, tmp_path)
    ident = Identifier(segment_params=params_for_cell(cell))
    ident.set_bodies(item_bodies(item, tmp_path / "bodies"))
    with CellWorld(cell) as w:
        for pid, T in lay.items():
            w.spawn_part(pid, tmp_path / "parts" / f"{int(pid[1:]):02d}.obj", T)
        for arm in w.arms:
            w.set_joints(arm, cell.raw["arms"][arm]["clear"])
        w.step(120)
        truth = w.part_poses()
        _, depth, _, K = w.render_camera(noise=True)
    res = ident.detect(depth, K, cell.camera.pose_world())
    assert len([d for d in res.detections if d.body is not None]) == 7
    for d in res.detections:
        part = int(d.body.id)
        est = transform_points(d.T_world_body, np.asarray(item.meshes[part].vertices))
        err = min(cKDTree(transform_points(truth[q], np.asarray(item.meshes[int(q[1:])].vertices))).query(est)[0].max()
                  for q in truth if item.equivalence[int(q[1:])] == item.equivalence[part])
        assert err < 0.01, (d.body.id, err)  # the farthest corner (the bottom board half hidden: 8.6 mm)


@pytest.mark.parametrize("seed", [100, 101, 102])
def test_the_chair_is_built_on_its_side_and_no_rack_board_hides_another(cell, items, seed):
    """SUNDVIK's first step joins a side frame and the backrest: that frame is the build's base and lies flat on the
    table (the chair is built on its side, every part going in from above). Boards stand in the racks as they go in
    (the backrest with its long axis up), and none stands behind one in its rack that hides it from the camera."""
    item = items["sundvik"]
    base = layout_base(item)
    assert item.part_names[base] == "side_frame_1"
    meshes, lay = _layout(item, cell, seed)
    pts = {p: transform_points(lay[p], np.asarray(m.vertices)) for p, m in meshes.items()}
    lo, hi = pts[f"p{base}"].min(0), pts[f"p{base}"].max(0)
    assert lo[2] == pytest.approx(0.0, abs=1e-6) and hi[2] - lo[2] < 0.04  # flat: its 35 mm thickness is its height
    assembled = np.concatenate([transform_points(lay[f"p{base}"], np.asarray(m.vertices)) for m in item.meshes])
    assert assembled[:, 2].min() > -1e-6  # the whole chair on its side stands on the table
    back = pts["p3"]
    assert np.ptp(back[:, 2]) == pytest.approx(box_shape(np.asarray(meshes["p3"].vertices))[2][0], abs=0.005)
    from m2s_ros.core.mesh import sample_surface

    # on its short end, it is taken above its centroid only (held off it, it swung 7 deg in the fingers)
    surf = transform_points(lay["p3"], sample_surface(meshes["p3"], 2000, seed=0)[0])
    gs = grasp_candidates(surf)
    assert gs and all(np.linalg.norm(g.T_world_tool[:2, 3] - surf.mean(0)[:2]) < 0.003 for g in gs)
    slots = rack_slots(cell)
    racked = {}
    for p in meshes:
        if p in (f"p{base}", "p1") or not is_board(meshes[p]):
            continue
        local = [transform_points(np.linalg.inv(s[2]), pts[p]) for s in slots]
        mid = [abs(q[:, 1].min() + q[:, 1].max()) / 2 for q in local]
        k = int(np.argmin(mid))
        assert mid[k] < 0.002, f"{p} is not in a slot"
        racked[p] = (slots[k][0], slots[k][1], local[k][:, 0].min(), local[k][:, 0].max(), local[k][:, 2].max())
    assert len(racked) == 2  # the backrest and the seat; the other side frame lies on the table as it goes in
    R_base, R_other = lay[f"p{base}"][:3, :3], lay["p1"][:3, :3]
    assert abs((R_base.T @ R_other)[2, 2]) > 0.99 and (R_base @ R_other.T)[2, 2] > 0.99  # turned about z only
    assert np.ptp(pts["p1"][:, 2]) < 0.04 and pts["p1"][:, 2].min() == pytest.approx(0.0, abs=1e-6)
    from m2s_ros.core.mesh import sample_surface

    g = grasp_candidates(transform_points(lay["p1"], sample_surface(meshes["p1"], 2048, seed=0)[0]))
    assert g and g[0].kind == "member_top" and g[0].approach @ (0, 0, -1) > 0.99
    for a, (ra, ka, a0, a1, ha) in racked.items():
        for b, (rb, kb, b0, b1, hb) in racked.items():
            if ra == rb and ka < kb and min(a1, b1) - max(a0, b0) > 0.5 * (b1 - b0):
                assert ha < hb - 0.08, f"{a} hides {b}"
    # the rails stand upright in slots too (upright in the chair on its side), taken at their top end from above
    for p in ("p4", "p5"):
        assert np.ptp(pts[p][:, 2]) == pytest.approx(0.225, abs=0.003)
        g = grasp_candidates(pts[p])
        assert g and g[0].kind == "stick_top" and g[0].approach @ (0, 0, -1) > 0.99
        assert g[0].T_world_tool[2, 3] == pytest.approx(pts[p][:, 2].max() - 0.05, abs=0.002)
        assert {round(float(x.T_world_tool[2, 3]), 4) for x in g} == {round(float(g[0].T_world_tool[2, 3]), 4)}


def test_a_rail_registered_on_its_end_in_a_slot_is_set_on_the_plate(cell, items):
    """A part racked on its short end (a rail that goes in standing) is held by the slot like a board on its long
    edge: registered 30 mm high and 8 deg off, it is set upright on the plate."""
    from scipy.spatial.transform import Rotation

    from m2s_ros.core.mesh import sample_surface
    from m2s_ros.core.perception.fixtures import slots_of_cell, snap_to_slot

    rail = items["sundvik"].meshes[4]
    slot = slots_of_cell(cell)[1]
    up = box_shape(np.asarray(rail.vertices))[1][:, 0]  # the long axis, up
    T_true = board_in_rack(rail, slot.T_world_slot, upright_rotations(rail, up=up, max_height=0.4)[0])
    pts = sample_surface(rail, 2000, seed=0)[0]
    assert np.ptp(transform_points(T_true, pts)[:, 2]) > 0.2
    T_reg = T_true.copy()
    T_reg[:3, :3] = Rotation.from_euler("x", 8, degrees=True).as_matrix() @ T_reg[:3, :3]
    T_reg[2, 3] += 0.03
    T = snap_to_slot(T_reg, pts, transform_points(T_true, pts), slots_of_cell(cell))
    assert T is not None
    assert np.abs(transform_points(T, pts) - transform_points(T_true, pts)).max() < 2e-3


def test_a_frame_lying_flat_is_taken_from_above_across_a_bar_and_a_solid_board_is_not(items):
    """SUNDVIK's side frame lying flat: top-down across one of its outer bars (about 32 mm), where the opening
    beside it leaves the inner finger room; the fingers straddle the bar. The seat, a solid board, has no such
    grasp."""
    from m2s_ros.core.mesh import sample_surface
    from m2s_ros.core.planning.grasps import member_grasps

    chair = items["sundvik"]
    R = np.eye(4)
    R[:3, :3] = [[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]]  # the frame's thin axis (x) up
    pts = transform_points(R, sample_surface(chair.meshes[2], 2048, seed=0)[0])
    pts[:, 2] -= pts[:, 2].min()
    gs = member_grasps(pts)
    assert gs
    for g in gs:
        assert g.approach @ (0, 0, -1) > 0.99 and 0.02 < g.width < 0.05
        close = g.T_world_tool[:3, 1]
        p = g.T_world_tool[:3, 3]
        # material under the tool point, none at either finger 3 cm out along the closing axis
        d = np.linalg.norm((pts - p)[:, :2], axis=1)
        assert (d < 0.01).sum() > 0
        for side in (1, -1):
            q = p + side * (g.width / 2 + 0.012) * close
            assert (np.linalg.norm((pts - q)[:, :2], axis=1) < 0.006).sum() == 0
    seat = sample_surface(chair.meshes[0], 2048, seed=0)[0]
    assert member_grasps(seat) == []
