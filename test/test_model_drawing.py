"""The drawing-decided pose pipeline (core/model/drawing.py): recovers a known item's poses from its own drawing,
takes symmetric and swapped answers, puts depth where parts touch, and says so when the drawing disagrees."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from m2s_ros.core.furniture.dataset import component_cloud, part_samples
from m2s_ros.core.furniture.generator import demo_stool
from m2s_ros.core.furniture.render import fit_camera, render_meshes, sample_view, surface_centroid
from m2s_ros.core.geometry import invert, transform_points
from m2s_ros.core.model.drawing import Drawing, DrawingPoseEstimator, box_frame, estimate_views, make_estimator


@pytest.fixture(scope="module")
def step1():
    """The demo stool's first step (seat + two identical legs), drawn at 576 px (as the cell draws it) from a seeded manual view."""
    item = demo_stool()
    comps = item.tree_steps()[0]
    parts = sorted(p for c in comps for p in c)
    meshes = [item.meshes[p] for p in parts]
    az, el = sample_view(np.random.default_rng(0))
    cam = fit_camera(meshes, az, el, item.up, size=576, center=surface_centroid(meshes))  # the cell draws 576 px
    image = render_meshes(meshes, cam, part_ids=parts)
    samples = part_samples(item, 600)
    clouds = [component_cloud(item, c, samples, 600) for c in comps]
    equiv = [int(item.equivalence[c[0]]) for c in comps]
    return {"item": item, "comps": comps, "cam": cam, "image": image, "clouds": clouds, "equiv": equiv,
            "meshes": [[item.meshes[p] for p in c] for c in comps], "view": (az, el)}


def _camera_errors(step, poses) -> list[float]:
    """Per component: mean distance (m) of its points placed by the estimate to the nearest equivalent component
    placed by the truth (identical parts may trade places; a symmetric part's turn leaves its points in place)."""
    out = []
    G = step["cam"].T_cam_world
    for i, p in enumerate(poses):
        pa = transform_points(p.T_cam_canon @ invert(p.T_mesh_canon), step["clouds"][i])
        errs = []
        for j, cl in enumerate(step["clouds"]):
            if step["equiv"][j] == step["equiv"][i]:
                pb = transform_points(G, cl)
                errs.append(max(cKDTree(pb).query(pa)[0].mean(), cKDTree(pa).query(pb)[0].mean()))
        out.append(min(errs))
    return out


def test_the_view_is_read_from_the_line_angles(step1) -> None:
    az, el = step1["view"]
    a, e, _ = estimate_views(Drawing.from_image(step1["image"]), top=1)[0]
    # the azimuth is known up to the quarter turns that each part's orientation absorbs
    d_az = (np.degrees(a - az) + 45) % 90 - 45
    assert abs(d_az) < 4 and abs(np.degrees(e - el)) < 6


def test_the_pipeline_recovers_a_known_item_from_its_own_drawing(step1) -> None:
    est = DrawingPoseEstimator()
    poses = est.estimate(step1["image"], step1["clouds"], step1["equiv"], meshes=step1["meshes"])
    errs = _camera_errors(step1, poses)
    assert max(errs) < 0.015, errs  # the PA threshold (CD < 0.01 m^2) is ~7 cm; this is 1.5 cm
    assert min(p.confidence for p in poses) > 0.9


def test_identical_parts_may_swap_and_symmetric_parts_take_any_symmetric_pose(step1) -> None:
    est = DrawingPoseEstimator()
    # the two legs given in the other order, the seat's cloud turned by its own symmetry (a quarter turn)
    order = [0, 2, 1]
    T = np.eye(4)
    T[:3, :3] = box_frame(step1["item"].meshes[0]) @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]) \
        @ box_frame(step1["item"].meshes[0]).T
    c0 = step1["item"].meshes[0].centroid
    T[:3, 3] = c0 - T[:3, :3] @ c0
    clouds = [transform_points(T, step1["clouds"][0])] + [step1["clouds"][k] for k in order[1:]]
    meshes = [[step1["item"].meshes[0].copy().apply_transform(T)]] + [step1["meshes"][k] for k in order[1:]]
    equiv = [step1["equiv"][k] for k in order]
    poses = est.estimate(step1["image"], clouds, equiv, meshes=meshes)
    swapped = dict(step1, clouds=[step1["clouds"][k] for k in order], equiv=equiv)
    # score the turned seat against its own turned cloud: undo the turn on the estimate
    poses[0].T_mesh_canon = invert(T) @ poses[0].T_mesh_canon
    assert max(_camera_errors(swapped, poses)) < 0.015


def test_a_depth_offset_is_resolved_by_contact(step1) -> None:
    est = DrawingPoseEstimator()
    comps = est._components(step1["clouds"], step1["equiv"], step1["meshes"])
    G = step1["cam"].T_cam_world
    R = np.array([G[:3, :3] @ c.T_in_canon[:3, :3] for c in comps])
    t = np.array([G[:3, :3] @ c.T_in_canon[:3, 3] + G[:3, 3] for c in comps])
    moved = t.copy()
    moved[1, 2] += 0.08  # a leg pushed 8 cm along the viewing axis: the drawing does not change
    drawing = Drawing.from_image(step1["image"])
    scale = step1["cam"].scale * drawing.size / step1["image"].shape[0]  # the estimator works at <= 256 px
    fixed = est._depths(comps, R, moved, scale, drawing)
    # legs sit in 8 mm dowel holes in the generated items; touching, not interpenetrating, is 8 mm short of that
    assert np.abs(fixed[:, 2] - t[:, 2]).max() < 0.02
    assert abs((fixed[1, 2] - fixed[0, 2]) - (t[1, 2] - t[0, 2])) < 0.02


def test_a_blank_or_unrelated_drawing_gives_low_confidence(step1) -> None:
    est = DrawingPoseEstimator()
    blank = np.full((256, 256), 255, np.uint8)
    poses = est.estimate(blank, step1["clouds"], step1["equiv"], meshes=step1["meshes"])
    assert len(poses) == 3 and all(p.confidence == 0.0 for p in poses)
    rng = np.random.default_rng(0)
    noise = np.where(rng.random((256, 256)) < 0.02, 0, 255).astype(np.uint8)
    poses = est.estimate(noise, step1["clouds"], step1["equiv"], meshes=step1["meshes"])
    assert max(p.confidence for p in poses) < 0.5


def test_bad_input_is_refused_with_a_reason(step1) -> None:
    est = DrawingPoseEstimator()
    with pytest.raises(ValueError, match="NaN"):
        est.estimate(step1["image"], [np.full((5, 3), np.nan)], [0])
    with pytest.raises(ValueError, match="no components"):
        est.estimate(step1["image"], [], [])
    with pytest.raises(ValueError, match="unknown pose method"):
        make_estimator("magic")


def _truth(est, step, drawing):
    """The components and their true (R, t) in the estimator's camera (the drawing's camera at its working size)."""
    comps = est._components(step["clouds"], step["equiv"], step["meshes"])
    G = step["cam"].T_cam_world
    R = np.array([G[:3, :3] @ c.T_in_canon[:3, :3] for c in comps])
    t = np.array([G[:3, :3] @ c.T_in_canon[:3, 3] + G[:3, 3] for c in comps])
    return comps, R, t, step["cam"].scale * drawing.size / step["image"].shape[0]


def _hidden_leg_step() -> tuple:
    """Step 2: the seat with two legs, and two more legs, one of them hidden behind the seat in this view."""
    item = demo_stool()
    comps_parts = item.tree_steps()[1]
    parts = sorted(p for c in comps_parts for p in c)
    meshes = [item.meshes[p] for p in parts]
    cam = fit_camera(meshes, np.radians(35.0), np.radians(30.0), item.up, size=256, center=surface_centroid(meshes))
    samples = part_samples(item, 600)
    step = {"cam": cam, "image": render_meshes(meshes, cam, part_ids=parts),
            "clouds": [component_cloud(item, c, samples, 600) for c in comps_parts],
            "equiv": [100, 1, 1], "meshes": [[item.meshes[p] for p in c] for c in comps_parts]}
    est = DrawingPoseEstimator()
    drawing = Drawing.from_image(step["image"])
    comps, R, t, s = _truth(est, step, drawing)
    # the base's legs in the camera frame
    base_legs = [transform_points(np.r_[np.c_[R[0], t[0]], [[0, 0, 0, 1]]], p.vertices).mean(0)
                 for p in comps[0].parts if len(p.vertices) and p.area < 0.5 * comps[0].area]
    return est, drawing, comps, R, t, s, base_legs


def _centre(comps, k, R, t) -> np.ndarray:
    return R[k] @ comps[k].mesh.vertices.mean(0) + t[k]


def test_a_leg_the_drawing_hides_goes_where_the_seat_symmetry_puts_a_copy() -> None:
    """Put the hidden leg inside a leg already there (the drawing does not change): it is completed at a free
    corner, and keeps its completion's confidence when re-scored (the drawing shows none of it)."""
    est, drawing, comps, R, t, s, base_legs = _hidden_leg_step()
    f1, conf = est.score(drawing, comps, R, t, s)
    wrong_t = t.copy()
    wrong_t[2] += base_legs[0] - _centre(comps, 2, R, t)
    sol = {"R": R.copy(), "t": wrong_t, "s": s, "score": f1, "conf": conf}
    done = est._complete(drawing, comps, sol)
    free = [_centre(comps, 1, R, t), _centre(comps, 2, R, t)]  # where the two new legs belong (either takes either)
    got = _centre(comps, 2, done["R"], done["t"])
    assert min(np.linalg.norm(got - f) for f in free) < 0.002
    assert done["conf"][2] > 0.9 and done["completed"] == {2: pytest.approx(done["score"])}
    _, again = est.score(drawing, comps, done["R"], done["t"], s)
    assert est._completed_conf(done, again)[2] == pytest.approx(done["conf"][2])


def test_a_leg_in_front_of_a_leg_only_doubles_its_lines() -> None:
    """A leg at its own corner adds lines of its own to the render; one just in front of a base leg (along the
    viewing axis, so in the same place in the image) draws that leg's lines again and adds nothing, and one hidden
    behind the seat shows nothing: the drawing hides it, it does not double anything."""
    est, drawing, comps, R, t, s, base_legs = _hidden_leg_step()
    assert not est._doubles(drawing, comps, R, t, s, 1) and not est._doubles(drawing, comps, R, t, s, 2)
    front = min(base_legs, key=lambda c: c[2])  # the base leg nearest the camera (camera z is depth)
    moved = t.copy()
    moved[2] += front - _centre(comps, 2, R, t) - np.array([0.0, 0.0, 0.045])  # a leg's width (36 mm) and more
    assert est._doubles(drawing, comps, R, moved, s, 2)


def test_a_doubling_leg_goes_to_a_free_corner_even_when_every_copy_adds_nothing(monkeypatch) -> None:
    """Where every candidate copy adds nothing to the render either (a slot the drawing all but hides shows a
    sliver that is on the ink anyway: the stool's layout 110 and 111), the leg doubling a base leg still goes to a
    free corner, the best-scoring copy farthest from the others, and is not left where it doubles."""
    from m2s_ros.core.model.drawing import _gap, _pose
    from m2s_ros.core.planning.collision import convex_from_points

    est, drawing, comps, R, t, s, base_legs = _hidden_leg_step()
    front = min(base_legs, key=lambda c: c[2])
    hulls = [[convex_from_points(np.asarray(p.vertices, float)) for p in c.parts] for c in comps]
    gap = -1.0
    for d in np.arange(0.030, 0.070, 0.0005):  # beside the base leg, touching it: neither inside nor floating
        moved = t.copy()
        moved[2] += front - _centre(comps, 2, R, t) + d * R[2][:, 1]  # across the leg (axis 0 is its length)
        gap = _gap(hulls[2], _pose(R[2], moved[2]), hulls[0], _pose(R[0], t[0]))
        if gap > 0.0:
            break
    assert 0.0 < gap < 0.002
    # this leg doubles the base leg's lines, and so would each of its copies
    monkeypatch.setattr(DrawingPoseEstimator, "_doubles", lambda self, dr, cs, R_, t_, s_, k, f=None: k == 2)
    f1, conf = est.score(drawing, comps, R, moved, s)
    done = est._complete(drawing, comps, {"R": R.copy(), "t": moved, "s": s, "score": f1, "conf": conf})
    free = [_centre(comps, 1, R, t), _centre(comps, 2, R, t)]
    got = _centre(comps, 2, done["R"], done["t"])
    assert min(np.linalg.norm(got - f) for f in free) < 0.002
    assert 2 in done.get("completed", {})


def test_the_joint_refinement_keeps_square_parts_square(step1) -> None:
    """Started 3 px off on each leg, the refinement keeps the legs' rotations relative to the seat (the parts turn
    together) and brings the legs closer. Not all the way: a leg's position along its length shows only at its
    foot, and the chamfer's minimum lies a few mm from the truth (docs/pose_model.md)."""
    est = DrawingPoseEstimator()
    drawing = Drawing.from_image(step1["image"])
    comps, R, t, s = _truth(est, step1, drawing)
    start = t.copy()
    start[1, :2] += 3.0 / s
    start[2, :2] -= 3.0 / s
    out = est._refine(drawing, comps, {"R": R.copy(), "t": start, "s": s})
    for k in (1, 2):
        rel_in, rel_out = R[0].T @ R[k], out["R"][0].T @ out["R"][k]
        assert np.degrees(np.arccos(np.clip((np.trace(rel_in.T @ rel_out) - 1) / 2, -1, 1))) < 0.05
        d_in = np.linalg.norm((start[k] - start[0])[:2] - (t[k] - t[0])[:2])
        d_out = np.linalg.norm((out["t"][k] - out["t"][0])[:2] - (t[k] - t[0])[:2])
        assert d_out < 0.85 * d_in
    assert est.chamfer(drawing, comps, out["R"], out["t"], out["s"]) < est.chamfer(drawing, comps, R, start, s)


def test_line_orientation_tells_lines_apart_and_ignores_their_direction() -> None:
    from m2s_ros.core.model.drawing import line_orientation

    img = np.zeros((64, 64), bool)
    img[10, 5:60] = True        # horizontal
    img[20:60, 40] = True       # vertical
    o = line_orientation(img)
    assert o[10, 20, 0] < -0.9 and o[40, 40, 0] > 0.9   # doubled angles 180 and 0 deg: opposite
    flipped = line_orientation(img[::-1, ::-1])
    np.testing.assert_allclose(flipped[::-1, ::-1][10, 20], o[10, 20], atol=1e-5)


def test_copies_a_symmetry_maps_onto_each_other_are_made_to_agree(step1) -> None:
    """A leg slid 8 mm along its blind direction (its length in the image, contact kept: only its foot shows it) is
    brought back by its twin, whose same error the drawing sees across the twin's length."""
    est = DrawingPoseEstimator()
    drawing = Drawing.from_image(step1["image"])
    comps, R, t, s = _truth(est, step1, drawing)
    d = est._blind_direction(comps[1], R[1])
    assert d is not None and abs(d[2]) > 0.1  # it moves along the viewing axis as well
    moved = t.copy()
    moved[1] += 0.008 * d
    f1, conf = est.score(drawing, comps, R, moved, s)
    out = est._symmetrize(drawing, comps, {"R": R.copy(), "t": moved, "s": s, "score": f1, "conf": conf})
    rel = lambda tt, k: tt[k] - tt[0]  # noqa: E731
    assert np.linalg.norm(rel(out["t"], 1) - rel(t, 1)) < 0.004
    assert np.linalg.norm(rel(out["t"], 2) - rel(t, 2)) < 0.004


def test_a_weakly_confirmed_answer_is_searched_again_from_jittered_clouds_and_the_better_kept():
    """The restart policy of the drawing search (its inner search replaced by a scripted one): below restart_below
    it starts again from clouds jittered by restart_jitter, at most `restarts` times, and keeps the answer whose
    weakest component the drawing confirms best; a confirmed first answer is not searched again."""
    from m2s_ros.core.model.drawing import DrawingPoseEstimator
    from m2s_ros.core.model.inference import ComponentPose

    class Scripted(DrawingPoseEstimator):
        def __init__(self, confidences, **kw):
            super().__init__(network=None, **kw)
            self.script, self.inputs = list(confidences), []

        def _estimate_once(self, image, clouds, equiv=None, meshes=None):
            self.inputs.append([np.asarray(c).copy() for c in clouds])
            conf = self.script.pop(0)
            return [ComponentPose(np.eye(4), np.eye(4), confidence=c) for c in conf]

    clouds = [np.random.default_rng(0).normal(size=(50, 3))]
    img = np.zeros((64, 64), np.uint8)
    est = Scripted([[0.5], [0.95], [0.99]], restarts=2, restart_below=0.9, restart_jitter=1e-4)
    out = est.estimate(img, clouds)
    assert out[0].confidence == 0.95 and len(est.inputs) == 2  # stopped once confirmed
    shift = np.abs(est.inputs[1][0] - clouds[0])
    assert 0 < shift.max() < 1e-3 and np.array_equal(est.inputs[0][0], clouds[0])
    est = Scripted([[0.6], [0.4], [0.5]], restarts=2)
    assert est.estimate(img, clouds)[0].confidence == 0.6 and len(est.inputs) == 3  # the best of three
    est = Scripted([[0.97]])
    assert est.estimate(img, clouds)[0].confidence == 0.97 and len(est.inputs) == 1


def test_a_search_over_its_cpu_budget_is_not_restarted():
    """Past budget_s CPU seconds a weakly confirmed answer is kept as it is: no restart widens the search."""
    import time

    from m2s_ros.core.model.drawing import DrawingPoseEstimator
    from m2s_ros.core.model.inference import ComponentPose

    class Slow(DrawingPoseEstimator):
        calls = 0

        def _estimate_once(self, image, clouds, equiv=None, meshes=None):
            Slow.calls += 1
            t = time.process_time()
            while time.process_time() - t < 0.05:  # CPU, not sleep: the budget counts CPU seconds
                pass
            return [ComponentPose(np.eye(4), np.eye(4), confidence=0.5)]

    clouds = [np.random.default_rng(0).normal(size=(50, 3))]
    img = np.zeros((64, 64), np.uint8)
    assert Slow(network=None, restarts=2, budget_s=0.01).estimate(img, clouds)[0].confidence == 0.5
    assert Slow.calls == 1
    Slow.calls = 0
    Slow(network=None, restarts=2, budget_s=None).estimate(img, clouds)
    assert Slow.calls == 3


def test_a_search_over_its_budget_still_finishes_its_best_arrangement(step1, caplog) -> None:
    import logging

    est = DrawingPoseEstimator(network=None, budget_s=1e-6)
    with caplog.at_level(logging.INFO, logger="m2s_ros.core.model.drawing"):
        poses = est.estimate(step1["image"], step1["clouds"], step1["equiv"], meshes=step1["meshes"])
    assert "over its budget" in caplog.text
    assert len(poses) == 3 and all(np.all(np.isfinite(p.T_cam_canon)) for p in poses)
    assert all(0.0 <= p.confidence <= 1.0 for p in poses)
    assert est.last_debug.get("score", 0.0) > 0.5  # an arrangement was refined, not the fallback


def test_a_part_placed_wrong_does_not_drag_the_others_off_their_lines(step1) -> None:
    """The frame's origin (the parts' centroid) is taken along the viewing axis only: the drawing is centred on
    it, so a leg placed 30 cm off leaves the seat and the other leg where their lines are."""
    est = DrawingPoseEstimator()
    drawing = Drawing.from_image(step1["image"])
    comps, R, t, s = _truth(est, step1, drawing)
    moved = t.copy()
    moved[2, 0] += 0.3
    out = est._depths(comps, R, moved, s, drawing)
    assert np.abs(out[:, :2] - moved[:, :2]).max() < 1e-9
    assert abs((out[1, 2] - out[0, 2]) - (t[1, 2] - t[0, 2])) < 0.02


def test_a_board_locked_one_thickness_off_is_moved_back(step1) -> None:
    """The seat moved by its thickness across its faces (its two faces draw two lines that far apart): the
    thickness moves bring it back and the chamfer drops."""
    est = DrawingPoseEstimator()
    drawing = Drawing.from_image(step1["image"])
    comps, R, t, s = _truth(est, step1, drawing)
    B = box_frame(comps[0].mesh)
    ext = np.ptp(np.asarray(comps[0].mesh.vertices) @ B, axis=0)
    a = int(np.argmin(ext))
    start = t.copy()
    start[0] += ext[a] * (R[0] @ B[:, a])
    f1, conf = est.score(drawing, comps, R, start, s)
    sol = {"R": R.copy(), "t": start, "s": s, "score": f1, "conf": conf}
    out = est._thickness_moves(drawing, comps, sol)
    off = lambda tt: np.linalg.norm((tt[0] - tt[1]) - (t[0] - t[1]))  # noqa: E731 - the seat relative to a leg
    assert off(out["t"]) < 0.5 * off(start)
    assert est.chamfer(drawing, comps, out["R"], out["t"], out["s"]) < est.chamfer(drawing, comps, R, start, s)


def test_mirror_twins_in_each_others_places_are_swapped_back() -> None:
    """Two legs alike but not identical (one carries a dowel on its side), found in each other's places: the
    swap is tried, explains the drawing better, and each leg goes home."""
    import trimesh

    item = demo_stool()
    comps_ix = item.tree_steps()[0]
    parts = sorted(p for c in comps_ix for p in c)
    meshes = {p: item.meshes[p] for p in parts}
    leg = comps_ix[2][0]
    lo, hi = meshes[leg].bounds
    dowel = trimesh.creation.box([0.012, 0.012, 0.05])
    dowel.apply_translation([hi[0] + 0.006, 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])])
    meshes[leg] = trimesh.util.concatenate([meshes[leg], dowel])
    az, el = sample_view(np.random.default_rng(0))
    cam = fit_camera(list(meshes.values()), az, el, item.up, size=576, center=surface_centroid(list(meshes.values())))
    image = render_meshes([meshes[p] for p in parts], cam, part_ids=parts)
    from m2s_ros.core.mesh import sample_surface
    ms = [[meshes[c[0]]] for c in comps_ix]
    clouds = [sample_surface(m[0], 600, seed=k)[0] for k, m in enumerate(ms)]
    step = {"clouds": clouds, "equiv": [0, 1, 2], "meshes": ms, "cam": cam, "image": image}
    est = DrawingPoseEstimator()
    drawing = Drawing.from_image(image)
    comps, R, t, s = _truth(est, step, drawing)
    from m2s_ros.core.model.drawing import _aligning, _pose
    Ta, Tb = _pose(R[1], t[1]), _pose(R[2], t[2])
    Na, Nb = Tb @ _aligning(comps[1].mesh, comps[2].mesh), Ta @ _aligning(comps[2].mesh, comps[1].mesh)
    R2, t2 = R.copy(), t.copy()
    R2[1], t2[1], R2[2], t2[2] = Na[:3, :3], Na[:3, 3], Nb[:3, :3], Nb[:3, 3]
    f1, conf = est.score(drawing, comps, R2, t2, s)
    out = est._swap_alike(drawing, comps, {"R": R2, "t": t2, "s": s, "score": f1, "conf": conf})
    assert out["score"] > f1
    for k in (1, 2):
        assert np.linalg.norm(out["t"][k] - t[k]) < 0.02, (k, out["t"][k], t[k])
