"""Camera rendering in a separate process, so the physics loop never stalls on a frame.

PyBullet's CPU renderer holds the GIL for the whole frame (about 0.2 s at 640x480 here), which a thread cannot
hide. The render process keeps a visual-only mirror `CellWorld`; each frame the physics side sends the joint
angles and part poses (`CellWorld.scene_state`), the mirror draws them and sends the images back.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import threading
from typing import Any

import numpy as np

from m2s_ros.core.cell_config import CellConfig

log = logging.getLogger(__name__)


def _serve(conn: Any, cell: CellConfig) -> None:
    from m2s_ros.core.sim.world import CellWorld

    world = CellWorld(cell, grasp_assist=False)
    version = None
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            try:
                if msg.get("parts_version") == version:
                    msg = {k: v for k, v in msg.items() if k != "parts"}
                world.apply_scene_state(msg)
                version = msg.get("parts_version", version)
                rgb, depth, seg, K = world.render_camera(noise=False)
                conn.send(("ok", rgb, depth, seg, K))
            except Exception as e:  # noqa: BLE001 - report to the caller, keep serving
                conn.send(("error", f"{type(e).__name__}: {e}"))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        world.close()


class RenderProcess:
    """`render(scene_state) -> (rgb, depth, seg, K)` answered by a child process (noise-free depth)."""

    def __init__(self, cell: CellConfig, timeout: float = 10.0):
        ctx = mp.get_context("spawn")  # never fork a process that runs ROS threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, cell), name="cell_sim_render", daemon=True)
        self._proc.start()
        child.close()
        self.timeout = timeout
        self._sent_version: int | None = None
        self._pending = False  # a request timed out: its answer is still to come down the pipe
        self._lock = threading.Lock()  # one request in flight on the pipe

    def render(self, state: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            return self._render(state)

    def _render(self, state: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self._proc.is_alive():
            raise RuntimeError("render process is not running")
        if self._pending:
            # read and drop the late answer first: sending while the child blocks writing a 3 MB frame that nobody
            # reads would block both ends for good (a loaded start-up once stopped the camera that way)
            if not self._conn.poll(self.timeout):
                raise TimeoutError(f"render process still busy with an earlier frame after {self.timeout:.0f} s")
            self._conn.recv()
            self._pending = False
        if state.get("parts_version") == self._sent_version:
            state = {k: v for k, v in state.items() if k != "parts"}  # the mirror has these parts already
        self._conn.send(state)
        if not self._conn.poll(self.timeout):
            self._pending, self._sent_version = True, None
            raise TimeoutError(f"render process did not answer within {self.timeout:.0f} s")
        reply = self._conn.recv()
        if reply[0] != "ok":
            self._sent_version = None
            raise RuntimeError(f"render failed: {reply[1]}")
        self._sent_version = state.get("parts_version")
        return reply[1], reply[2], reply[3], reply[4]

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=1.0)
