"""Identical parts (core/assembly/identity.py): which one is which, the simulator's names for them, and the
simulator's insertion error, without ROS."""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from m2s_ros.core.assembly import identity
from m2s_ros.core.geometry import invert, make_pose, pose_from_rpy, transform_points


def _leg(at=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """A 3 x 4 x 20 cm block whose mesh is stored at `at` (as the assembled item stores each of its legs)."""
    return trimesh.creation.box((0.03, 0.04, 0.2), transform=make_pose(at))


def _same_place(mesh_a, T_a, mesh_b, T_b) -> float:
    """Largest distance from mesh a's vertices (at T_a) to mesh b's (at T_b): 0 when the shapes coincide."""
    a, b = transform_points(T_a, mesh_a.vertices), transform_points(T_b, mesh_b.vertices)
    return float(cKDTree(b).query(a)[0].max())


def test_identical_classes_are_one_part_bodies_of_a_group():
    bodies = {"p0": [0], "p1": [1], "p2": [2], "p3": [3, 4], "p5": [5]}
    classes = identity.identical_classes(bodies, [[1, 2], [3, 5], [0]])
    assert classes == [["p1", "p2"]]  # p3 holds two parts, p5 is then alone in its class, p0 has no twin
    assert identity.identical_classes({"p2": [2], "p1": [1]}, [[1, 2]]) == [["p2", "p1"]]  # the bodies' order


def test_match_nearest_is_the_least_total_distance():
    here = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    there = np.array([[2.1, 0.0], [-0.1, 0.0], [0.9, 0.0]])
    assert sorted(identity.match_nearest(here, there)) == [(0, 1), (1, 2), (2, 0)]


def test_assign_identical_gives_each_part_the_slot_on_its_side_with_its_own_shape():
    # two identical legs stored 0.3 m apart in their mesh frames (assembled-pose meshes)
    meshes = {1: _leg((-0.15, 0.0, 0.1)), 2: _leg((0.15, 0.0, 0.1))}
    # leg 1 lies on the right of the table, leg 2 on the left; their slots: leg 1's on the left, leg 2's on the right
    poses = {"p1": make_pose([0.5, 0.0, 0.0]), "p2": make_pose([-0.5, 0.0, 0.0])}
    targets = {"p1": make_pose([-0.2, 0.1, 0.0]), "p2": make_pose([0.2, 0.1, 0.0])}
    cache: dict[int, np.ndarray] = {}
    out = identity.assign_identical([["p1", "p2"]], {"p1": 1, "p2": 2}, targets, poses, meshes, cache)
    assert sorted(cache) == [1, 2]  # the PCA frames are kept for the next step
    # each takes the other's slot (the one on its own side), and its shape lands exactly where that slot's shape is
    assert _same_place(meshes[1], out["p1"], meshes[2], targets["p2"]) < 1e-6
    assert _same_place(meshes[2], out["p2"], meshes[1], targets["p1"]) < 1e-6
    here = identity.part_centre(meshes[1], poses["p1"])
    assert np.linalg.norm(identity.part_centre(meshes[1], out["p1"])[:2] - here[:2]) < \
        np.linalg.norm(identity.part_centre(meshes[1], targets["p1"])[:2] - here[:2])
    # a class of one, or no class: targets unchanged
    assert identity.assign_identical([], {}, targets, poses, meshes) == targets


def test_resolve_identities_keeps_identical_parts_where_they_are_expected():
    # two identical legs stored in different places and turned (an assembled item's meshes: corners of a seat)
    turn = pose_from_rpy((0.0, 0.0, 0.0), (0.0, 0.0, np.pi / 2))
    leg2 = _leg((0.1, 0.0, 0.1))
    leg2.apply_transform(turn)
    meshes = {0: trimesh.creation.box((0.3, 0.3, 0.02)), 1: _leg((0.1, 0.0, 0.1)), 2: leg2}
    expected = {"p0": make_pose([0.0, 0.0, 0.01]), "p1": make_pose([-0.3, 0.2, 0.02]),
                "p2": make_pose([0.3, 0.2, 0.02]) @ invert(turn)}
    # perception told the two legs apart the other way round (a few mm off where each was expected): each pose is
    # in the mesh frame of the id it was given
    seen = {"p0": expected["p0"], "p1": make_pose([0.302, 0.2, 0.02]),
            "p2": make_pose([-0.299, 0.2, 0.02]) @ invert(turn)}
    out = identity.resolve_identities(seen, expected, [[1, 2]], meshes, single=["p0", "p1", "p2"])
    # each id keeps the detection nearest where it was expected, its own shape exactly where that detection is
    assert _same_place(meshes[1], out["p1"], meshes[2], seen["p2"]) < 1e-6
    assert _same_place(meshes[2], out["p2"], meshes[1], seen["p1"]) < 1e-6
    assert _same_place(meshes[1], out["p1"], meshes[1], expected["p1"]) < 0.01
    assert np.allclose(out["p0"], seen["p0"])
    # a leg fastened into another body (not a one-part body) keeps what perception said
    kept = identity.resolve_identities(seen, expected, [[1, 2]], meshes, single=["p0", "p2"])
    assert np.allclose(kept["p1"], seen["p1"]) and np.allclose(kept["p2"], seen["p2"])


def test_simulator_id_is_the_nearest_identical_simulator_part():
    meshes = {0: trimesh.creation.box((0.3, 0.3, 0.02)), 1: _leg((-0.1, 0, 0)), 2: _leg((0.1, 0, 0))}
    truth = {"p0": np.eye(4), "p1": make_pose([0.4, 0.0, 0.0]), "p2": make_pose([-0.4, 0.0, 0.0])}
    # we saw our leg 1 where the simulator has its leg 2 (its mesh centroid at -0.3)
    seen = make_pose([-0.2, 0.0, 0.0])
    assert identity.simulator_id("p1", seen, truth, [[1, 2]], meshes) == "p2"
    assert identity.simulator_id("p1", None, truth, [[1, 2]], meshes) == "p1"  # not seen: our own name
    assert identity.simulator_id("p0", np.eye(4), truth, [[1, 2]], meshes) == "p0"  # no twin


def test_pose_as_part_is_the_same_shape_in_our_parts_mesh_frame():
    meshes = {1: _leg((-0.15, 0.0, 0.1)), 2: _leg((0.15, 0.0, 0.1))}
    T_q = pose_from_rpy([0.1, -0.2, 0.05], [0.0, 0.0, 0.7])
    assert np.allclose(identity.pose_as_part(T_q, 2, 2, meshes), T_q)
    T_i = identity.pose_as_part(T_q, 2, 1, meshes)  # the simulator holds its leg 2 where we fastened our leg 1
    assert _same_place(meshes[1], T_i, meshes[2], T_q) < 1e-4


def test_off_target_details_reads_the_simulators_message():
    msg = "p1 is off target: position_error 0.0123 m, angle_error 0.25 rad (capture 0.01 m / 0.087 rad)"
    assert identity.off_target_details(msg) == {"position_error": 0.0123, "angle_error": 0.25}
    assert identity.off_target_details("position_error inf m, angle_error inf rad")["angle_error"] == float("inf")
    assert identity.off_target_details("something else") == {}


def test_ids():
    assert identity.body_id(7) == "p7" and identity.part_of("p12") == 12


def test_a_twin_seen_where_another_id_is_expected_takes_that_id_not_the_unseen_ones():
    """Three identical slats; p1 (fastened edge-on to the camera) is not seen, and perception called the slat lying
    where p2 is expected p1: it is p2, and p1 stays unseen (not 647 mm from where it was fastened)."""
    meshes = {0: trimesh.creation.box((0.3, 0.3, 0.02)), 1: _leg((0.0, 0.0, 0.0)), 2: _leg((0.0, 0.0, 0.0)),
              3: _leg((0.0, 0.0, 0.0))}
    expected = {"p1": make_pose([0.15, 0.0, 0.07]), "p2": make_pose([-0.34, 0.4, 0.06]),
                "p3": make_pose([-0.34, 0.47, 0.06])}
    seen = {"p1": make_pose([-0.341, 0.4, 0.06]), "p3": make_pose([-0.342, 0.47, 0.06])}
    out = identity.resolve_identities(seen, expected, [[1, 2, 3]], meshes, single=["p1", "p2", "p3"])
    assert set(out) == {"p2", "p3"}
    assert np.allclose(out["p2"], seen["p1"]) and np.allclose(out["p3"], seen["p3"])


def test_jumped_bodies_are_measured_at_their_first_parts_centroid():
    from m2s_ros.core.assembly.runner import Body

    meshes = {0: _leg((0.3, 0.0, 0.1)), 1: _leg((-0.3, 0.0, 0.1))}
    grown = Body("p0", [0, 1], {0: np.eye(4), 1: np.eye(4)})
    alone = Body("p1", [1], {1: np.eye(4)})
    expected = {"p0": np.eye(4), "p1": np.eye(4)}
    # p0 turned half a turn about its frame's origin: its frame moved 0 mm, its first part's centroid 0.6 m
    turned = pose_from_rpy([0.0, 0.0, 0.0], [0.0, 0.0, np.pi])
    seen = {"p0": turned, "p1": make_pose((0.04, 0.0, 0.0))}
    out = identity.jumped([grown, alone], seen, expected, meshes)
    assert set(out) == {"p0"} and abs(out["p0"] - 0.6) < 1e-9  # p1 moved 40 mm: below the 50 mm jump
    assert identity.jumped([alone], {"p1": make_pose((0.06, 0.0, 0.0))}, expected, meshes) == {"p1": 0.06}
    assert identity.jumped([alone], {}, expected, meshes) == {}  # not seen: nothing to test


def test_a_belief_holds_only_where_the_image_explains_it_at_least_as_well():
    assert identity.hypothesis_holds({"score": 500.0, "n_points": 300}, {"score": 400.0, "n_points": 900})
    assert identity.hypothesis_holds({"score": 400.0, "n_points": 300}, {"score": 400.0, "n_points": 300})
    assert not identity.hypothesis_holds({"score": 399.0, "n_points": 300}, {"score": 400.0, "n_points": 300})
    # nothing there: a belief with too few points explained never stands, however poorly the detection scores
    assert not identity.hypothesis_holds({"score": 10.0, "n_points": 20}, {"score": -5000.0, "n_points": 0})
