"""Line-drawing renderer: deterministic, hidden lines removed, lines where the geometry's edges project."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from m2s_ros.core.furniture.generator import FAMILIES, demo_stool, generate_item
from m2s_ros.core.furniture.item import ikea_manual_root, load_item
from m2s_ros.core.furniture.render import (Camera, fit_camera, item_camera, look_rotation, rasterize, render_item,
                                           render_manual, render_meshes, sample_sheet, sample_view)


def test_deterministic_per_seed() -> None:
    it = generate_item("stool", 3)
    a = render_item(it, seed=5, size=160)
    b = render_item(it, seed=5, size=160)
    c = render_item(it, seed=6, size=160)
    assert a.dtype == np.uint8 and a.shape == (160, 160)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert set(np.unique(a)) <= {0, 255}


@pytest.mark.parametrize("family", FAMILIES)
def test_drawings_look_like_line_drawings(family: str) -> None:
    img = render_item(generate_item(family, 1), seed=2, size=200)
    black = (img == 0).mean()
    assert 0.01 < black < 0.25
    border = np.concatenate([img[:4].ravel(), img[-4:].ravel(), img[:, :4].ravel(), img[:, -4:].ravel()])
    assert (border == 255).all(), "the drawing is fitted inside the frame"


def test_camera_distribution_and_axes() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        az, el = sample_view(rng)
        d = (np.rad2deg(az) - 45.0) % 90.0
        assert min(d, 90.0 - d) <= 15.0 + 1e-9
        assert np.deg2rad(30) <= el <= np.deg2rad(60)
        R = look_rotation(az, el, np.array([0, 0, 1.0]))
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        up_cam = R @ np.array([0, 0, 1.0])
        assert up_cam[1] < 0, "world up points up in the image (y down)"
        assert R[2, 2] < 0, "looking down at the item"


def test_hidden_lines_are_removed() -> None:
    big = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    small = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    small.apply_translation((0, 0, -0.6))  # straight behind the big box for a camera looking down -z
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera above, looking down (OpenCV: z forward)
    cam = Camera(T, size=128, scale=200.0)
    assert np.array_equal(render_meshes([big, small], cam), render_meshes([big], cam))
    small.apply_translation((0, 0, 1.2))  # now in front: its outline shows
    assert not np.array_equal(render_meshes([big, small], cam), render_meshes([big], cam))


def test_cube_edges_project_onto_lines() -> None:
    cube = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    cam = fit_camera([cube], np.deg2rad(40), np.deg2rad(50), np.array([0, 0, 1.0]), size=256)
    img = render_meshes([cube], cam)
    dist = cv2.distanceTransform((img > 0).astype(np.uint8), cv2.DIST_L2, 3)
    V = cube.vertices
    on_edge = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.isclose(np.linalg.norm(V[i] - V[j]), 0.3):  # one of the 12 edges
                pts = np.array([V[i] * (1 - t) + V[j] * t for t in np.linspace(0.1, 0.9, 9)])
                uv, _ = cam.project_world(pts)
                d = dist[uv[:, 1].astype(int), uv[:, 0].astype(int)]
                on_edge.append(bool((d <= 1.5).all()))
    assert sum(on_edge) == 9, "from above a diagonal, 9 of a cube's 12 edges are visible, all drawn"


def test_buffers_and_perspective() -> None:
    it = demo_stool()
    cam = item_camera(it, seed=1, size=96)
    buf = rasterize(it.meshes, cam)
    assert set(np.unique(buf.part)) == {-1, 0, 1, 2, 3, 4} or set(np.unique(buf.part)) <= {-1, 0, 1, 2, 3, 4}
    assert np.isfinite(buf.depth[buf.part >= 0]).all()
    assert np.allclose(np.linalg.norm(buf.normal[buf.part >= 0], axis=1), 1.0, atol=1e-5)
    pcam = fit_camera(it.meshes, 0.8, 0.9, it.up, size=96, ortho=False)
    img = render_meshes(it.meshes, pcam)
    assert 0.01 < (img == 0).mean() < 0.3


def test_manual_pages_and_sheet(tmp_path) -> None:
    it = demo_stool()
    paths = render_manual(it, tmp_path / "manual", seed=0, page_size=(300, 420))
    assert [p.name for p in paths] == ["cover.png", "step_1.png", "step_2.png"]
    page = cv2.imread(str(paths[1]), cv2.IMREAD_GRAYSCALE)
    assert page.shape == (300, 420)
    # the step-number box: a dark square outline near the top-left corner
    assert (page[10:40, 10:50] < 128).any()
    sheet = sample_sheet(tmp_path / "sheet.png", items=[it, generate_item("box", 0)], size=96, per_row=3)
    img = cv2.imread(str(sheet), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (2 * 100, 3 * 100)


@pytest.mark.skipif(not (ikea_manual_root() / "main_data.json").exists(), reason="IKEA-Manual not present")
def test_renders_ikea_manual_meshes() -> None:
    it = load_item("Bench/applaro")
    img = render_item(it, seed=0, size=160)
    assert 0.02 < (img == 0).mean() < 0.3
    assert np.array_equal(img, render_item(it, seed=0, size=160))
