"""The board racks localise the boards standing in them, as a real fixture does.

Registration of a board seen face-on is weak in its own plane (ICP slides along a flat face, and the rack's fins
hide the bottom edge): measured 4-8 mm off in the cell, against 0.6 mm for parts lying on the table. A board
standing in a slot is held by the rack: upright, on the plate, across the slot. Only its place along the slot and
which way round it stands are left to perception, and the first is read from the cluster's extent along the slot
(its vertical side edges are in full view), the second from the registration.
"""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import numpy as np

from m2s_ros.core.geometry import invert, transform_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Slot:
    T_world_slot: np.ndarray  # on the plate's top surface, on the slot's centre line; x along it, z up
    width: float  # m, between the fins
    length: float  # m, the rack's length along the slot
    stop_x: float | None = None  # slot-frame x of the end stop's inner face (boards stand against it), or None


def slots_of_cell(cell: object) -> tuple[Slot, ...]:
    """Every rack slot of a cell config (`CellConfig.racks`)."""
    out = []
    for r in getattr(cell, "racks", ()):
        T = r.T_world_rack()
        for y, w in zip(r.slot_offsets(), r.slot_widths):
            S = np.eye(4)
            S[:3, 3] = (0.0, y, r.plate)
            out.append(Slot(T @ S, float(w), float(r.length), r.stop_x()))
    return tuple(out)


def _cube_rotations() -> np.ndarray:
    """The 24 proper rotations that map the axes onto the axes."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1.0, 1.0), repeat=3):
            M = np.zeros((3, 3))
            for i, (j, s) in enumerate(zip(perm, signs)):
                M[i, j] = s
            if np.linalg.det(M) > 0:
                mats.append(M)
    return np.array(mats)


_CUBE = _cube_rotations()


def snap_to_slot(T_world_body: np.ndarray, body_points: np.ndarray, seen: np.ndarray, slots: tuple[Slot, ...],
                 max_tilt_deg: float = 15.0, max_shift: float = 0.03, max_rise: float = 0.06,
                 max_stop: float = 0.06) -> np.ndarray | None:
    """The board's pose as its slot holds it, or None when the registered pose is not a board standing in a slot
    (then the registration stands). `body_points`: the model's surface in the body frame; `seen`: the cluster's
    world points explained by this detection. Across the slot and along it the registration may be `max_shift` off;
    upwards `max_rise`: a board face-on slides up its own plane (the fins hide its bottom edge), and a board whose
    footprint is in the slot stands on the plate. A slot with an end stop: a board whose end is registered within
    `max_stop` of it, or through it, stands against it."""
    from m2s_ros.core.planning.grasps import box_shape

    _, B, ext, _ = box_shape(body_points)  # the board's box axes (longest, middle, thinnest) in the body frame
    T_body_box = np.eye(4)
    T_body_box[:3, :3] = B
    pts = transform_points(T_world_body, body_points)
    for slot in slots:
        if ext[2] >= slot.width:
            continue
        T_slot_box = invert(slot.T_world_slot) @ T_world_body @ T_body_box
        local = transform_points(invert(slot.T_world_slot), pts)
        # standing in this slot: thin axis across it, the middle axis up (on its long edge) or the longest (on its
        # end, as a part that goes in standing is racked), near its floor and centre line
        R = T_slot_box[:3, :3]
        C = _CUBE[np.argmax([np.trace(M.T @ R) for M in _CUBE])]
        tilt = np.degrees(np.arccos(np.clip((np.trace(C.T @ R) - 1) / 2, -1, 1)))
        if tilt > max_tilt_deg or abs(C[1, 2]) < 0.5:
            continue
        if abs(float(np.median(local[:, 1]))) > slot.width / 2 + max_shift or not (
                -max_shift <= local[:, 2].min() <= max_rise):
            continue
        if np.any(np.abs(local[:, 0]) > slot.length / 2 + 0.1):
            continue
        T_new = np.eye(4)
        T_new[:3, :3] = C @ B.T  # body rotation in the slot frame
        posed = transform_points(T_new, body_points)
        lo, hi = posed.min(axis=0), posed.max(axis=0)
        x = (lo[0] + hi[0]) / 2
        x = (local[:, 0].min() + local[:, 0].max()) / 2  # the registration's, unless the whole length is in view
        s = transform_points(invert(slot.T_world_slot), np.asarray(seen, float))
        if len(s) >= 50:
            sx0, sx1 = np.percentile(s[:, 0], [0.5, 99.5])
            if abs((sx1 - sx0) - (hi[0] - lo[0])) < 0.015:
                x = (sx0 + sx1) / 2
        stopped = False
        if slot.stop_x is not None:
            # against the end stop: where the registered end nearer it is within max_stop of it (a hidden inner
            # end lets registration slide along the slot; the stop does not)
            half = (hi[0] - lo[0]) / 2
            end = local[:, 0].max() if slot.stop_x > 0 else local[:, 0].min()
            beyond = float(np.sign(slot.stop_x)) * (end - slot.stop_x)  # > 0: through the stop, which cannot be
            if -max_stop < beyond < 0.15:
                x, stopped = slot.stop_x - np.sign(slot.stop_x) * (half + 0.0005), True
        T_new[:3, 3] = [x - (lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, 0.0005 - lo[2]]
        T = slot.T_world_slot @ T_new
        d = transform_points(invert(slot.T_world_slot), transform_points(T, body_points).mean(0)[None])[0] - \
            transform_points(invert(slot.T_world_slot), pts.mean(0)[None])[0]
        # the drop onto the plate is bounded above, the slide to the stop by max_stop
        shift = abs(d[1]) if stopped else np.linalg.norm(d[:2])
        if shift > max_shift:
            log.debug("slot snap would move a board %.0f mm: registration kept", shift * 1e3)
            continue
        return T
    return None
