"""Insertion judged by the world (m2s_ros.core.sim.design, CellWorld.fasten): the design, the capture range, swaps of
identical parts, symmetric variants, and a part fastened exactly at its design pose."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.furniture.generator import demo_stool
from m2s_ros.core.furniture.item import write_item
from m2s_ros.core.geometry import invert, make_pose, rotation_geodesic, transform_points
from m2s_ros.core.sim.design import Capture, Design, mesh_shape_symmetries
from m2s_ros.core.sim.world import CellWorld, OffTarget

LEGS = ["p1", "p2", "p3", "p4"]


@pytest.fixture(scope="module")
def stool():
    return demo_stool()


@pytest.fixture(scope="module")
def design(stool) -> Design:
    meshes = {f"p{i}": m for i, m in enumerate(stool.meshes)}
    return Design.from_meshes(meshes, classes=[LEGS], connections=[("p0", leg) for leg in LEGS])


def _upside_down(xyz=(0.05, -0.02, 0.45)) -> np.ndarray:
    """T_world_item of a stool assembled upside down (seat on the table), as the cell builds it."""
    return make_pose(xyz, Rotation.from_euler("x", 180, degrees=True).as_quat())


def _about_centre(T: np.ndarray, centre: np.ndarray, shift=(0, 0, 0), rotvec=(0, 0, 0)) -> np.ndarray:
    """T moved by `shift` and turned by `rotvec` about the part's centre (world frame)."""
    c = transform_points(T, centre[None])[0]
    R = make_pose(np.zeros(3), Rotation.from_rotvec(rotvec).as_quat())
    return make_pose(c + np.asarray(shift)) @ R @ make_pose(-c) @ T


def test_square_seat_has_its_flips(stool):
    # the PCA frame of a square board lies anywhere in its plane: the box frame finds the four flips
    assert len(mesh_shape_symmetries(stool.meshes[0])) == 8
    assert len(mesh_shape_symmetries(stool.meshes[1])) == 8


@pytest.mark.parametrize("shift,angle", [((0.020, 0, 0), 0.0), ((0, 0, 0), 10.0), ((0, 0.014, 0), 7.0)])
def test_a_part_off_its_design_pose_is_refused(design, stool, shift, angle):
    F = _upside_down()
    leg = _about_centre(F, stool.meshes[1].centroid, shift, np.radians(angle) * np.array([0, 1, 0]))
    j = design.judge_fastening("p1", "p0", {"p1": leg}, {"p0": F})
    assert not j.ok and j.reason == "off_target" and not j.poses
    assert j.position_error == pytest.approx(np.linalg.norm(shift), abs=1e-6)
    assert j.angle_error == pytest.approx(np.radians(angle), abs=1e-6)
    assert "not fastened" in j.message()


def test_a_part_within_range_snaps_to_the_design_pose(design, stool):
    F = _upside_down()
    leg = _about_centre(F, stool.meshes[1].centroid, (0.004, -0.005, 0.003), np.radians(3.0) * np.array([1, 0, 0]))
    j = design.judge_fastening("p1", "p0", {"p1": leg}, {"p0": F})
    assert j.ok, j.message()
    assert j.position_error == pytest.approx(np.linalg.norm([0.004, 0.005, 0.003]), abs=1e-6)
    assert j.angle_error == pytest.approx(np.radians(3.0), abs=1e-6)
    # the snapped pose is a design pose: the leg's shape lies exactly in one of the seat's four corners
    corners = [transform_points(F, stool.meshes[k].vertices) for k in range(1, 5)]
    got = transform_points(j.poses["p1"], stool.meshes[1].vertices)
    assert min(np.abs(np.sort(got, 0) - np.sort(c, 0)).max() for c in corners) < 1e-9


def test_a_wider_capture_range_accepts_what_the_default_refuses(design, stool):
    F = _upside_down()
    leg = _about_centre(F, stool.meshes[1].centroid, (0.02, 0, 0))
    assert not design.judge_fastening("p1", "p0", {"p1": leg}, {"p0": F}).ok
    assert design.judge_fastening("p1", "p0", {"p1": leg}, {"p0": F}, Capture(0.03, np.radians(5))).ok


def test_identical_parts_may_trade_places_and_symmetric_variants_fill_a_slot(design, stool):
    F = _upside_down()
    # leg p3's shape in leg p1's corner, upside down (a symmetric variant of a square leg)
    flip = make_pose(np.zeros(3), Rotation.from_euler("y", 180, degrees=True).as_quat())
    c3 = stool.meshes[3].centroid
    shape_map = make_pose(stool.meshes[1].centroid - c3)  # identical boxes: p3's shape moved onto p1's
    leg3 = F @ shape_map @ make_pose(c3) @ flip @ make_pose(-c3)
    j = design.judge_fastening("p3", "p0", {"p3": leg3}, {"p0": F})
    assert j.ok and j.position_error < 1e-6 and j.angle_error < 1e-6, j.message()
    # then p1 takes another free corner; p3's corner is taken
    group = {"p0": F, "p3": j.poses["p3"]}
    j1 = design.judge_fastening("p1", "p0", {"p1": F @ make_pose(stool.meshes[2].centroid - stool.meshes[1].centroid)},
                                group)
    assert j1.ok and j1.slots["p1"] != j1.slots["p3"], j1.message()
    # a second leg pushed into the corner that is already taken is refused
    on_p3 = j.poses["p3"] @ make_pose(c3 - stool.meshes[1].centroid)  # p1's shape where p3's is
    j2 = design.judge_fastening("p1", "p0", {"p1": on_p3}, group)
    assert not j2.ok and j2.position_error > 0.1


def test_parts_not_joined_in_the_design_are_not_fastened(design, stool):
    F = _upside_down()
    # two legs, each where the assembled item puts it, fastened to each other: legs do not join legs
    j = design.judge_fastening("p2", "p1", {"p2": F}, {"p1": F})
    assert not j.ok and j.reason == "not_connected"


@pytest.fixture()
def world(tmp_path, stool):
    item_dir = tmp_path / "stool"
    write_item(stool, item_dir)
    w = CellWorld(CellConfig.load(), cache_dir=tmp_path / "cache")
    meshes = {f"p{i}": item_dir / "parts" / f"{i:02d}.obj" for i in range(len(stool.meshes))}
    yield w, meshes
    w.close()


def test_world_fastens_at_the_design_pose_or_refuses_off_target(world, design, stool):
    w, meshes = world
    F = make_pose((0.0, 0.0, 0.45), Rotation.from_euler("x", 180, degrees=True).as_quat())
    w.spawn_part("p0", meshes["p0"], F)
    w.fasten("p0", "table")  # a clamp is never judged
    w.set_design(design)
    leg_design = F
    off = _about_centre(leg_design, stool.meshes[1].centroid, (0.020, 0.0, 0.0))
    w.spawn_part("p1", meshes["p1"], off)
    w.fasten("p1", "world")  # hold it in the air, as a gripper would
    with pytest.raises(OffTarget) as e:
        w.fasten("p1", "p0")
    assert e.value.judgement.reason == "off_target" and e.value.judgement.position_error == pytest.approx(0.02, abs=1e-4)
    assert "p0" not in w.parts["p1"].joints
    w.unfasten("p1", "world")
    near = _about_centre(leg_design, stool.meshes[1].centroid, (0.003, -0.004, 0.002),
                         np.radians(2.0) * np.array([0, 0, 1]))
    w.set_part_pose("p1", near)
    w.fasten("p1", "world")
    j = w.fasten("p1", "p0")
    assert j is not None and j.ok and "p0" in w.parts["p1"].joints
    T_rel = invert(w.part_pose("p0")) @ w.part_pose("p1")
    T_design = invert(F) @ j.poses["p1"]
    np.testing.assert_allclose(T_rel, T_design, atol=1e-6)  # exactly at the design pose
    w.unfasten("p1", "world")
    w.step(240)
    T_rel = invert(w.part_pose("p0")) @ w.part_pose("p1")
    assert np.linalg.norm(T_rel[:3, 3] - T_design[:3, 3]) < 2e-3
    assert rotation_geodesic(T_rel[:3, :3], T_design[:3, :3]) < np.radians(0.5)
    # the parts of the design stay joined to where they belong; a swap of identical legs is accepted
    w.spawn_part("p2", meshes["p2"], F @ make_pose(stool.meshes[4].centroid - stool.meshes[2].centroid))
    j2 = w.fasten("p2", "p0")
    # the seat settled a little; slots are named in the item frame each judgement anchors, and the square seat's
    # variants tie exactly, so compare p1's and p2's slots within the one judgement
    assert j2.ok and j2.position_error < 3e-3 and j2.slots["p2"] != j2.slots["p1"]


def test_world_without_design_fastens_where_the_part_is(world):
    w, meshes = world
    w.spawn_part("p0", meshes["p0"], make_pose((0, 0, 0.011)))
    w.spawn_part("p1", meshes["p1"], make_pose((0.3, 0, 0.2)))
    assert w.fasten("p1", "p0") is None and "p0" in w.parts["p1"].joints


def test_the_executive_reads_the_error_back_from_the_refusal(design, stool):
    """The error reply carries only text: the measured error is written so the executive can read it back."""
    from m2s_ros.nodes.assembly_executive import off_target_details

    F = _upside_down()
    leg = _about_centre(F, stool.meshes[1].centroid, (0.0, 0.03, 0.0), np.radians(6.0) * np.array([1, 0, 0]))
    j = design.judge_fastening("p1", "p0", {"p1": leg}, {"p0": F})
    got = off_target_details(j.message())
    assert got["position_error"] == pytest.approx(j.position_error, abs=1e-4)
    assert got["angle_error"] == pytest.approx(j.angle_error, abs=1e-4)
    assert off_target_details("something else") == {}


def test_identical_parts_map_onto_each_other_exactly(stool):
    """Legs of a square cross-section: their PCA axes may lie anywhere across the leg; the map is still exact."""
    from scipy.spatial import cKDTree

    from m2s_ros.core.sim.design import shape_map

    turned = make_pose((0.1, -0.2, 0.05), Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_quat())
    src = transform_points(turned, stool.meshes[1].vertices)  # leg 1 somewhere else, turned
    dst = np.asarray(stool.meshes[3].vertices)
    A = shape_map(src, dst)
    assert cKDTree(dst).query(transform_points(A, src))[0].max() < 1e-6
