"""The cell's render process: a frame that comes too late is dropped, and the next request gets its own picture
(a loaded start-up once left the camera answering one frame behind, then not at all)."""
from __future__ import annotations

import pytest
import trimesh

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import make_pose
from m2s_ros.core.sim.render import RenderProcess
from m2s_ros.core.sim.world import CellWorld


def test_after_a_timeout_the_next_frame_shows_the_next_state(tmp_path) -> None:
    cell = CellConfig.load()
    box = tmp_path / "box.obj"
    trimesh.creation.box((0.2, 0.2, 0.1)).export(box)
    with CellWorld(cell) as w:
        empty = w.scene_state()
        w.spawn_part("p0", str(box), make_pose([0.0, 0.0, 0.05]), static=True)
        with_box = w.scene_state()
    r = RenderProcess(cell, timeout=1e-4)  # the first frame needs the child's start-up: it cannot be this quick
    try:
        with pytest.raises(TimeoutError):
            r.render(empty)
        r.timeout = 60.0
        _rgb, depth_box, _seg, _K = r.render(with_box)
        _rgb, depth_empty, _seg, _K = r.render(empty)
    finally:
        r.close()
    near = depth_box < depth_empty - 0.05  # the box's top, 10 cm above the table
    assert near.sum() > 500, "the second request was answered with the first request's picture"
