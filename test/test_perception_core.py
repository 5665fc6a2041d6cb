"""Scene perception core: noise model, segmentation, identification by registration, reports, Set-of-Marks."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import transform_points
from m2s_ros.core.perception import scenes
from m2s_ros.core.perception.depth_noise import D435Noise, apply_depth_noise, depth_sigma
from m2s_ros.core.perception.identify import Identifier
from m2s_ros.core.perception.models import (
    body_from_spec,
    build_models,
    equivalent_pose,
    find_symmetry,
    pose_errors,
    symmetric_rotation_error,
)
from m2s_ros.core.perception.render import SceneRenderer
from m2s_ros.core.perception.segment import backproject
from m2s_ros.core.perception.som import labeled_image, mark_anchor
from m2s_ros.core.schemas import validate

TOL_M = 0.005
TOL_RAD = np.radians(3.0)


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return CellConfig.load()


@pytest.fixture(scope="module")
def parts(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], str]:
    d = tmp_path_factory.mktemp("parts")
    return scenes.write_test_parts(d), scenes.write_unknown_object(d)


@pytest.fixture(scope="module")
def renderer(cell: CellConfig):
    with SceneRenderer(cell.camera, cell.table_size) as r:
        yield r


@pytest.fixture(scope="module")
def ident(parts) -> Identifier:
    i = Identifier()
    i.set_bodies(parts[0])
    return i


def _verts(spec: dict) -> np.ndarray:
    return np.asarray(trimesh.load(spec["meshes"][0]["path"], force="mesh").vertices)


def _layout(specs: list[dict], seed: int) -> dict[str, np.ndarray]:
    return scenes.simple_layout({s["id"]: _verts(s) for s in specs}, np.random.default_rng(seed))


def _scene(renderer, specs, layout, noise_seed: int | None = 0, extra=()):
    items = [(s["meshes"][0]["path"], layout[s["id"]]) for s in specs if s["id"] in layout] + list(extra)
    view = renderer.render(items)
    depth = view.depth if noise_seed is None else apply_depth_noise(view.depth, view.K,
                                                                     np.random.default_rng(noise_seed))
    return view, depth


def _assert_recovered(result, ident, layout, ids):
    """Each expected part found within tolerance; equivalent parts (the two sticks) may swap."""
    bodies = {b.id: b for b in ident.bodies}
    found = {d.body.id: d for d in result.detections}
    for pid in ids:
        b = bodies[pid]
        cands = [o for o in ids if bodies[o].shape_class == b.shape_class]
        errs = [pose_errors(equivalent_pose(found[o].T_world_body, bodies[o], b), layout[pid], b)
                for o in cands if o in found]
        assert errs, f"{pid} not found; report: {result.to_json()}"
        t, r = min(errs, key=lambda e: e[0])
        assert t < TOL_M and r < TOL_RAD, f"{pid}: {t * 1e3:.1f} mm, {np.degrees(r):.2f} deg"


# -- noise and geometry -----------------------------------------------------------------------------------------
def test_noise_grows_with_distance_and_makes_edge_holes(cell: CellConfig) -> None:
    K = cell.camera.K
    assert depth_sigma(2.0, K[0, 0]) == pytest.approx(4 * depth_sigma(1.0, K[0, 0]))
    depth = np.full((120, 160), 1.0, np.float32)
    depth[:, 80:] = 2.0  # a step: holes expected along it
    out = apply_depth_noise(depth, K, np.random.default_rng(1), D435Noise(dropout_prob=0.0))
    near, far = out[:, 10:60], out[:, 100:150]
    assert np.std(near[near > 0]) < np.std(far[far > 0])
    assert np.mean(out[:, 74:84] == 0) > 0.3 and np.mean(out[:, 10:60] == 0) < 0.01
    again = apply_depth_noise(depth, K, np.random.default_rng(1), D435Noise(dropout_prob=0.0))
    assert np.array_equal(out, again)


def test_backprojection_matches_the_rendered_geometry(renderer, parts) -> None:
    specs = parts[0]
    T = scenes.lying_pose(_verts(specs[2]), 0.4, (0.1, 0.05))  # the block, 0.10 m high, flat
    view, depth = _scene(renderer, [specs[2]], {specs[2]["id"]: T}, noise_seed=None)
    cloud = backproject(depth, view.K, view.T_world_optical)
    seg = view.segmentation.reshape(-1)[cloud.pix]
    table = cloud.points[(seg < 0) & (np.abs(cloud.points[:, 2]) < 0.05)]
    assert abs(np.median(table[:, 2])) < 5e-4
    top = cloud.points[seg == 0]
    assert np.percentile(top[:, 2], 99) == pytest.approx(0.10, abs=1.5e-3)


# -- identification ---------------------------------------------------------------------------------------------
def test_known_scene_is_recovered(renderer, parts, ident) -> None:
    specs = parts[0]
    layout = _layout(specs, seed=3)
    view, depth = _scene(renderer, specs, layout)
    result = ident.detect(depth, view.K, view.T_world_optical)
    _assert_recovered(result, ident, layout, [s["id"] for s in specs])
    assert not result.missing and not result.unknown
    assert sorted(d.label for d in result.detections) == [1, 2, 3, 4]
    for d in result.detections:
        assert 0.9 < d.hyp.fitness <= 1.0 and 0.5 < d.hyp.visible_fraction <= 1.0
    payload = {"schema": "scene_parts", **result.to_json()}
    validate(json.loads(json.dumps(payload)), "scene_parts")
    assert payload["mode"] == "registration"


def test_empty_table_reports_everything_missing(renderer, ident) -> None:
    view, depth = _scene(renderer, [], {})
    result = ident.detect(depth, view.K, view.T_world_optical)
    assert result.detections == [] and result.unknown == []
    assert sorted(m["id"] for m in result.missing) == sorted(b.id for b in ident.bodies)
    assert "nothing above the table" in result.notes
    validate({"schema": "scene_parts", **result.to_json()}, "scene_parts")


def test_a_missing_part_is_reported(renderer, parts, ident) -> None:
    specs = parts[0]
    present = [s for s in specs if s["id"] != "block"]
    layout = _layout(present, seed=5)
    view, depth = _scene(renderer, present, layout)
    result = ident.detect(depth, view.K, view.T_world_optical)
    _assert_recovered(result, ident, layout, [s["id"] for s in present])
    assert [m["id"] for m in result.missing] == ["block"]
    assert result.missing[0]["reason"] == "not found in view"


def test_two_touching_parts_are_both_found(renderer, parts, ident) -> None:
    specs = parts[0]
    board, stick = specs[1], specs[0]
    T_board = scenes.lying_pose(_verts(board), 0.2, (0.0, 0.0))
    # the stick lies flat against the board's long edge: one cluster, two parts
    T_stick = scenes.lying_pose(_verts(stick), 0.2, (0.0, 0.0))
    pts = transform_points(T_board, _verts(board))
    axis = np.array([np.cos(0.2), np.sin(0.2)])
    normal = np.array([-axis[1], axis[0]])
    half_board = np.max((pts[:, :2] - pts[:, :2].mean(0)) @ normal)
    T_stick[:2, 3] += normal * (half_board + 0.02)
    layout = {board["id"]: T_board, stick["id"]: T_stick}
    view, depth = _scene(renderer, [board, stick], layout)
    result = ident.detect(depth, view.K, view.T_world_optical)
    assert result.n_candidates == 1  # they do touch
    _assert_recovered(result, ident, layout, [board["id"], stick["id"]])
    assert {m["id"] for m in result.missing} == {"block", "stick_b"}


def test_an_unknown_object_is_reported_not_matched(renderer, parts, ident) -> None:
    specs, cylinder = parts
    present = [specs[1], specs[2]]
    layout = _layout(present, seed=11)
    # the cylinder stands in a free corner of the table
    T_cyl = np.eye(4)
    T_cyl[:3, 3] = [0.45, 0.28, 0.06]
    for s in present:
        assert np.linalg.norm(transform_points(layout[s["id"]], _verts(s))[:, :2] - [0.45, 0.28], axis=1).min() > 0.08
    view, depth = _scene(renderer, present, layout, extra=[(cylinder, T_cyl)])
    result = ident.detect(depth, view.K, view.T_world_optical)
    _assert_recovered(result, ident, layout, [s["id"] for s in present])
    assert len(result.unknown) == 1
    u = result.unknown[0].to_json()
    assert np.allclose(u["centroid"][:2], [0.45, 0.28], atol=0.04)
    assert u["label"] == len(result.detections) + 1
    assert {m["id"] for m in result.missing} == {"stick_a", "stick_b"}


def test_subassembly_matched_as_one_body(renderer, parts, tmp_path) -> None:
    specs = parts[0]
    # board with a block fastened under one end, in the board's mesh frame (as a fastened subassembly would be)
    board_v = _verts(specs[1])
    T_rel = np.eye(4)
    T_rel[:3, 3] = board_v.mean(0) + np.array([0.0, 0.0, -0.06])
    body = {"id": "sub", "name": "board+block", "meshes": [
        {"path": specs[1]["meshes"][0]["path"]},
        {"path": str(tmp_path / "blk.obj"), "pose": {"position": [float(v) for v in T_rel[:3, 3]],
                                                      "orientation": [0.0, 0.0, 0.0, 1.0]}},
    ]}
    trimesh.creation.box([0.2, 0.15, 0.1]).export(str(tmp_path / "blk.obj"))
    model = body_from_spec(body)
    T_world_body = scenes.lying_pose(model.points, 0.5, (0.05, 0.0))
    view = renderer.render([(body["meshes"][0]["path"], T_world_body),
                            (str(tmp_path / "blk.obj"), T_world_body @ T_rel)])
    depth = apply_depth_noise(view.depth, view.K, np.random.default_rng(2))
    ident = Identifier()
    ident.set_bodies([body, specs[0]])
    result = ident.detect(depth, view.K, view.T_world_optical)
    found = {d.body.id: d for d in result.detections}
    assert set(found) == {"sub"} and not result.unknown
    t, r = pose_errors(found["sub"].T_world_body, T_world_body, ident.bodies[0])
    assert t < TOL_M and r < TOL_RAD
    assert found["sub"].body.meshes[1].endswith("blk.obj")


def test_oracle_mode_is_labelled(renderer, parts, ident) -> None:
    specs = parts[0]
    layout = _layout(specs, seed=4)
    view, depth = _scene(renderer, specs, layout)
    result = ident.detect(depth, view.K, view.T_world_optical, segmentation=view.segmentation)
    assert result.mode == "oracle_segmentation"
    assert any("ORACLE" in n for n in result.notes)
    _assert_recovered(result, ident, layout, [s["id"] for s in specs])


def test_bad_mesh_is_reported_missing_not_a_crash(renderer, parts) -> None:
    specs = parts[0]
    ident = Identifier()
    ident.set_bodies([specs[2], {"id": "ghost", "meshes": [{"path": "/nonexistent/ghost.obj"}]}])
    view, depth = _scene(renderer, [specs[2]], {specs[2]["id"]: scenes.lying_pose(_verts(specs[2]), 0.0, (0, 0))})
    result = ident.detect(depth, view.K, view.T_world_optical)
    assert [d.body.id for d in result.detections] == ["block"]
    ghost = [m for m in result.missing if m["id"] == "ghost"]
    assert ghost and "not found" in ghost[0]["reason"]


def test_no_bodies_and_garbage_depth_do_not_crash(cell: CellConfig) -> None:
    ident = Identifier()
    ident.set_bodies([])
    K, T = cell.camera.K, cell.camera.pose_world()
    for depth in (np.zeros((480, 640), np.float32), np.full((480, 640), np.nan, np.float32),
                  np.random.default_rng(0).uniform(0, 5, (480, 640)).astype(np.float32)):
        result = ident.detect(depth, K, T)
        assert result.detections == [] and result.missing == []


# -- models, symmetry, equivalence ----------------------------------------------------------------------------
def test_equivalent_parts_share_a_class_and_get_distinct_instances(renderer, parts, ident) -> None:
    cls = {b.id: b.shape_class for b in ident.bodies}
    assert cls["stick_a"] == cls["stick_b"] and len({cls["board"], cls["block"], cls["stick_a"]}) == 3
    specs = parts[0]
    layout = _layout(specs, seed=8)
    view, depth = _scene(renderer, specs, layout)
    result = ident.detect(depth, view.K, view.T_world_optical)
    ids = [d.body.id for d in result.detections]
    assert len(ids) == len(set(ids)) == 4
    # with a prior (the last capture), each stick keeps its identity
    prior = {d.body.id: d.T_world_body for d in result.detections}
    again = ident.detect(depth, view.K, view.T_world_optical, prior=prior)
    for d in again.detections:
        assert pose_errors(d.T_world_body, prior[d.body.id], d.body)[0] < 0.002


def test_symmetry_aware_rotation_error(tmp_path) -> None:
    trimesh.creation.box([0.4, 0.04, 0.04]).export(str(tmp_path / "stick.obj"))
    trimesh.creation.box([0.3, 0.2, 0.1]).export(str(tmp_path / "box.obj"))
    trimesh.creation.cylinder(radius=0.02, height=0.4, sections=48).export(str(tmp_path / "rod.obj"))
    bodies, _, failed = build_models([{"id": n, "meshes": [{"path": str(tmp_path / f"{n}.obj")}]}
                                      for n in ("stick", "box", "rod")])
    assert not failed
    stick, box, rod = bodies
    assert len(stick.symmetry.rotations) == 8 and stick.symmetry.axis is None
    assert len(box.symmetry.rotations) == 4
    assert rod.symmetry.axis is not None

    def rot(axis: str, deg: float) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        return Rotation.from_euler(axis, deg, degrees=True).as_matrix()

    I3 = np.eye(3)
    assert symmetric_rotation_error(rot("x", 90), I3, stick.symmetry, stick.T_body_canon) < 1e-6
    assert symmetric_rotation_error(rot("z", 180), I3, stick.symmetry, stick.T_body_canon) < 1e-6
    assert symmetric_rotation_error(rot("z", 90), I3, box.symmetry, box.T_body_canon) == pytest.approx(np.pi / 2)
    assert symmetric_rotation_error(rot("z", 37), I3, rod.symmetry, rod.T_body_canon) < 1e-6  # about its axis
    assert np.degrees(symmetric_rotation_error(rot("x", 5), I3, rod.symmetry, rod.T_body_canon)) == \
        pytest.approx(5.0, abs=1e-3)
    assert find_symmetry(stick.canon_points).rotations is not None


# -- Set-of-Marks ---------------------------------------------------------------------------------------------
def test_set_of_marks_image() -> None:
    rgb = np.full((120, 160, 3), 128, np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[20:60, 30:130] = True
    mask[20:100, 30:50] = True  # an L shape: its centroid is off the part, the anchor is not
    u, v = mark_anchor(mask)
    assert mask[v, u]
    out = labeled_image(rgb, [(7, mask, True), (8, np.zeros_like(mask), True)])
    assert out.shape == rgb.shape and out.dtype == np.uint8
    patch = out[v - 8:v + 9, u - 8:u + 9]
    assert (patch.sum(axis=2) == 0).sum() > 20 and (patch.min(axis=2) > 200).sum() > 5  # black box, white digit
    assert np.array_equal(rgb, np.full((120, 160, 3), 128, np.uint8))  # input untouched


def test_off_table_things_and_arm_bases_are_not_parts(renderer, parts, cell: CellConfig) -> None:
    from m2s_ros.core.perception.segment import params_for_cell

    specs = parts[0]
    block = specs[2]
    T_float = scenes.lying_pose(_verts(block), 0.3, (-0.1, 0.0))
    T_float[2, 3] += 0.30  # held up in the air, like a part in a gripper or an arm link
    T_base = np.eye(4)
    T_base[:3, 3] = [0.55, 0.0, 0.06]  # a cylinder where the right arm's base stands
    view = renderer.render([(block["meshes"][0]["path"], T_float), (parts[1], T_base)])
    ident = Identifier(segment_params=params_for_cell(cell))
    ident.set_bodies(specs)
    result = ident.detect(view.depth, view.K, view.T_world_optical)
    assert result.detections == []
    assert [u.resting for u in result.unknown] == [False]  # the floating block; the arm-base disc is ignored
    assert len(result.masks()) == 0  # nothing marked in the scene image
    assert result.to_json()["unknown"][0]["resting"] is False
