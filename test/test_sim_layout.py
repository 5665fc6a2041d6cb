"""Random part layouts (m2s_ros.core.sim.layout): stable, on the table, apart, reachable, base part centred."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import transform_points
from m2s_ros.core.sim.layout import random_layout
from m2s_ros.core.sim.world import CellWorld


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return CellConfig.load()


@pytest.fixture(scope="module")
def small_table() -> dict[str, trimesh.Trimesh]:
    """A small table in its assembled frame: a top on four legs (the top is the base part)."""
    top = trimesh.creation.box([0.24, 0.16, 0.02])
    top.apply_translation([0, 0, 0.17])
    meshes = {"top": top}
    for i, (x, y) in enumerate([(-0.1, -0.06), (0.1, -0.06), (-0.1, 0.06), (0.1, 0.06)]):
        leg = trimesh.creation.box([0.025, 0.025, 0.16])
        leg.apply_translation([x, y, 0.08])
        meshes[f"leg{i}"] = leg
    return meshes


def _footprints(layout, meshes):
    out = {}
    for pid, T in layout.items():
        pts = transform_points(T, np.asarray(meshes[pid].vertices))
        out[pid] = (pts[:, :2].min(axis=0), pts[:, :2].max(axis=0), pts[:, 2].min())
    return out


def test_layout_on_table_apart_and_deterministic(cell, small_table):
    # without the racks: legs that stand at their target and are short enough for a slot stand in one
    a = random_layout(small_table, cell, seed=5, base_part="top", racks=False)
    b = random_layout(small_table, cell, seed=5, base_part="top", racks=False)
    c = random_layout(small_table, cell, seed=6, base_part="top", racks=False)
    for pid in a:
        np.testing.assert_array_equal(a[pid], b[pid])
    assert any(not np.allclose(a[p], c[p]) for p in a)
    fp = _footprints(a, small_table)
    half = cell.table_size[:2] / 2
    for pid, (lo, hi, zmin) in fp.items():
        assert zmin == pytest.approx(0.0, abs=1e-9)  # resting on the table top
        assert np.all(lo >= -half) and np.all(hi <= half)
        np.testing.assert_allclose(np.linalg.det(a[pid][:3, :3]), 1.0, atol=1e-9)
    ids = list(fp)
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            (alo, ahi, _), (blo, bhi, _) = fp[ids[i]], fp[ids[j]]
            assert not (np.all(alo < bhi) and np.all(blo < ahi)), f"{ids[i]} overlaps {ids[j]}"


def test_base_part_central_in_assembled_pose_resting_on_it(cell, small_table):
    layout = random_layout(small_table, cell, seed=1, base_part="top")
    T = layout["top"]
    assert np.linalg.norm(T[:2, 3]) < 0.05  # near the centre
    # upside down: the item's assembled pose that rests on the top, so the legs go in above it
    item = {pid: transform_points(T, np.asarray(m.vertices)) for pid, m in small_table.items()}
    assert item["top"][:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert all(item[f"leg{i}"][:, 2].min() > 0.015 for i in range(4))
    # parts reachable by both arms where they fit (centres within the top-down reach of both bases)
    reach = [max(np.linalg.norm(layout[p][:2, 3] - a.base[:2, 3]) for a in cell.arms.values()) for p in layout]
    assert min(reach) < 0.7


def test_layout_is_physically_stable(cell, small_table, tmp_path):
    layout = random_layout(small_table, cell, seed=2, base_part="top")
    paths = {}
    for pid, m in small_table.items():
        paths[pid] = tmp_path / f"{pid}.obj"
        m.export(paths[pid])
    with CellWorld(cell, cache_dir=tmp_path / "cache") as w:
        for pid, T in layout.items():
            w.spawn_part(pid, paths[pid], T)
        w.step(240)
        for pid, T in layout.items():
            assert np.linalg.norm(w.part_pose(pid)[:3, 3] - T[:3, 3]) < 0.01, pid


def test_layout_refuses_what_cannot_fit(cell):
    huge = {f"p{i}": trimesh.creation.box([0.5, 0.5, 0.05]) for i in range(4)}
    with pytest.raises(ValueError, match="could not place"):
        random_layout(huge, cell, seed=0, max_tries=50)


def test_items_without_boards_ignore_the_racks(cell):
    """The demo stool (a seat as the base, sticks) has no board to stand in a rack: its layout is what it was."""
    from m2s_ros.core.furniture.generator import demo_stool

    meshes = {f"p{i}": m for i, m in enumerate(demo_stool().meshes)}
    a = random_layout(meshes, cell, seed=3, base_part="p0")
    b = random_layout(meshes, cell, seed=3, base_part="p0", racks=False)
    for pid in a:
        np.testing.assert_array_equal(a[pid], b[pid])
    lo, hi = cell.loose_area[:2], cell.loose_area[2:]
    for pid, (flo, fhi, _) in _footprints(a, meshes).items():
        assert np.all(flo >= lo - 1e-9) and np.all(fhi <= hi + 1e-9), pid  # the loose-parts area


def test_boards_stand_in_the_rack_on_their_side_of_the_item(cell):
    """A board whose place in the assembled item is off the centre line goes to the rack on that side, so the arm
    that takes it from the rack also reaches its place."""
    from m2s_ros.core.furniture.generator import generate_item
    from m2s_ros.core.sim.layout import rack_slots

    item = generate_item("knagglig", 0)
    meshes = {f"p{i}": m for i, m in enumerate(item.meshes)}
    slots = rack_slots(cell)
    for seed in (100, 101):
        lay = random_layout(meshes, cell, seed=seed, base_part="p0")
        for pid in meshes:
            if pid == "p0":
                continue
            here = transform_points(lay[pid], np.asarray(meshes[pid].vertices)).mean(axis=0)
            goal = transform_points(lay["p0"], np.asarray(meshes[pid].vertices)).mean(axis=0)
            slot = min(slots, key=lambda s: abs(s[2][1, 3] - here[1]) + abs(s[2][0, 3] - here[0]))
            assert abs(slot[2][1, 3] - here[1]) < 0.001  # centred across a slot (along it against its end stop)
            assert here[2] - (slot[2][2, 3] + np.ptp(transform_points(lay[pid], np.asarray(meshes[pid].vertices))[:, 2]) / 2) \
                == pytest.approx(0.0, abs=2e-3)  # standing on the rack's plate
            if abs(goal[0]) > 0.05:
                assert np.sign(here[0]) == np.sign(goal[0]), (seed, pid)


def test_sticks_are_laid_out_lying_never_on_their_end():
    """A leg on its end is a stable pose that the layout may draw; no top-down grasp takes it, so sticks lie."""
    from m2s_ros.core.furniture.generator import demo_stool
    from m2s_ros.core.sim.layout import _stands_on_end

    item = demo_stool()
    cell = CellConfig.load()
    meshes = {f"p{i}": m for i, m in enumerate(item.meshes)}
    layout = random_layout(meshes, cell, seed=103, base_part="p0")  # it drew p4 standing before
    for pid in ("p1", "p2", "p3", "p4"):
        assert not _stands_on_end(meshes[pid], layout[pid]), pid
        assert np.ptp(transform_points(layout[pid], meshes[pid].vertices)[:, 2]) < 0.05


def test_a_cached_layout_is_redrawn_when_the_cell_changes(cell, tmp_path):
    """The layout is cached beside the item, keyed by what draws it: a layout cached before the racks got their
    end stops had put the boards where perception no longer expected them (12 mm along the slot)."""
    import copy
    import dataclasses

    from m2s_ros.core.assembly.job import Job
    from m2s_ros.core.assembly.prepare import prepare_job

    (tmp_path / "manual").mkdir()
    job = Job(name="t", item="generated:variera:0", manual=str(tmp_path / "manual"), layout_seed=3)
    a = prepare_job(job, cell, cache=tmp_path / "items")
    again = prepare_job(job, cell, cache=tmp_path / "items")
    raw = copy.deepcopy(cell.raw)
    raw["fixtures"]["rack_left"]["stop"] = 0
    prepare_job(job, dataclasses.replace(cell, raw=raw), cache=tmp_path / "items")
    assert len(list((tmp_path / "items").rglob("layout_seed3_*.json"))) == 2  # drawn again, not read back
    for pid in a.layout:
        np.testing.assert_allclose(a.layout[pid], again.layout[pid], atol=1e-6)  # read back from the cache


def test_a_stool_layout_that_fits_only_on_a_late_draw_is_still_laid_out(cell):
    """Layout seed 105's stool fits on its 14th draw (the four legs turned at random fill the shared band): the job is
    laid out, not refused as 'does not fit'."""
    from m2s_ros.core.assembly.prepare import draw_layout
    from m2s_ros.core.furniture.generator import demo_stool

    layout = draw_layout(demo_stool(), cell, 105)
    assert sorted(layout) == ["p0", "p1", "p2", "p3", "p4"]
