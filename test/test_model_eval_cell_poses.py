"""`m2s-eval cell-poses` scoring: errors relative to the base, up to symmetries and swaps of identical parts."""
from __future__ import annotations

import numpy as np

from m2s_ros.core.assembly.symmetry import mesh_symmetries
from m2s_ros.core.furniture.generator import demo_stool
from m2s_ros.core.geometry import make_pose
from m2s_ros.evaluation.cell_poses import relative_errors


def test_relative_errors_take_the_design_up_to_symmetry_and_swaps() -> None:
    item = demo_stool()
    comps = [[0], [1], [2]]
    syms = [mesh_symmetries([item.meshes[c[0]]]) for c in comps]
    equiv = [0, 1, 1]
    M = [[item.meshes[c[0]]] for c in comps]
    cam = make_pose((0.1, -0.2, 1.5))  # any common camera: only poses relative to the base count
    exact = np.stack([cam] * 3)
    assert max(te for te, _ in relative_errors(exact, equiv, 0, syms, M)) < 1e-9
    # the two identical legs traded places: the same assembly
    swap = exact.copy()
    c1, c2 = item.meshes[1].centroid, item.meshes[2].centroid
    swap[1] = cam @ make_pose(c2 - c1)
    swap[2] = cam @ make_pose(c1 - c2)
    assert max(te for te, _ in relative_errors(swap, equiv, 0, syms, M)) < 1e-9
    # one leg 20 mm off: 20 mm, and the other still exact
    off = exact.copy()
    off[2] = cam @ make_pose((0.02, 0.0, 0.0))
    errs = relative_errors(off, equiv, 0, syms, M)
    assert abs(errs[2][0] - 0.02) < 1e-6 and errs[1][0] < 1e-9


def test_the_truth_is_scored_beside_the_answer_and_a_miss_is_told_apart() -> None:
    """Given the truth itself as the answer, the two scores agree and nothing is missed; given a leg 6 cm off in
    the image, the truth explains the drawing better: a miss of the search."""
    from m2s_ros.core.assembly.prepare import STEP_IMAGE_SIZE, step_camera, step_drawing
    from m2s_ros.core.mesh import sample_surface
    from m2s_ros.core.model.drawing import DrawingPoseEstimator
    from m2s_ros.core.model.inference import ComponentPose
    from m2s_ros.evaluation.cell_poses import truth_beside_answer

    item = demo_stool()
    comps = item.tree_steps()[0]
    parts = sorted(p for c in comps for p in c)
    image = step_drawing(item, parts, seed=5, size=STEP_IMAGE_SIZE)
    cam = step_camera(item, parts, seed=5, size=STEP_IMAGE_SIZE)
    meshes = [[item.meshes[p] for p in c] for c in comps]
    clouds = [sample_surface(ms[0], 600, seed=k)[0] for k, ms in enumerate(meshes)]
    equiv = [int(item.equivalence[c[0]]) for c in comps]
    est = DrawingPoseEstimator()
    cs = est._components(clouds, equiv, meshes)
    truth = [ComponentPose(cam.T_cam_world @ c.T_in_canon, c.T_in_canon) for c in cs]
    same = truth_beside_answer(est, image, cam, clouds, equiv, meshes, truth)
    assert same["miss"] == "drawing" and abs(same["truth_chamfer"] - same["answer_chamfer"]) < 1e-6
    off = [ComponentPose(p.T_cam_canon.copy(), p.T_mesh_canon) for p in truth]
    off[1].T_cam_canon[0, 3] += 0.06
    moved = truth_beside_answer(est, image, cam, clouds, equiv, meshes, off)
    assert moved["miss"] == "search" and moved["answer_chamfer"] > moved["truth_chamfer"] + 0.1
