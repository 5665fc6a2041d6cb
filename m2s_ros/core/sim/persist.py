"""The simulated world as a JSON state (parts, fastenings, arm joints, grippers) and back. ROS-free.

cell_sim writes it to a state file while it runs and loads it when it starts, so a simulator killed mid-job comes
back with the world the job left (crash-only). The item's design is kept beside it (cell_sim's `.design.json`), so a
simulator restarted mid-step judges the next insertion as the killed one would; the executive also sends it at every
`/assemble`.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from m2s_ros.core.geometry import pose_from_json, pose_to_json

log = logging.getLogger(__name__)
STATE_VERSION = 1


def world_state(world: Any) -> dict[str, Any]:
    """Everything a restarted simulator needs to look as this one does now (call with the physics lock held)."""
    parts = []
    for pid, part in world.parts.items():
        dyn = p.getDynamicsInfo(part.uid, -1, physicsClientId=world.client)
        parts.append({"id": pid, "index": int(part.index), "mesh": part.mesh, "pose": pose_to_json(world.part_pose(pid)),
                      "static": bool(part.static), "mass": float(dyn[0]), "friction": float(dyn[1]),
                      "color": [float(c) for c in part.extra.get("rgba", [])] or None,
                      "fastened_to": sorted(part.joints)})
    arms = {}
    for name in world.arms:
        s = world.joint_states(name)
        arms[name] = {"positions": [float(v) for v in s.positions], "gripper": float(world.arms[name].gripper_target)}
    return {"version": STATE_VERSION, "parts": parts, "arms": arms}


def restore_world(world: Any, state: dict[str, Any]) -> list[str]:
    """Rebuild `state` in an empty world: parts at their poses (same segmentation indices), then their fastenings
    (where they are: the relative poses are the saved ones), then the arms. Returns what could not be restored."""
    problems: list[str] = []
    if state.get("version") != STATE_VERSION:
        return [f"state version {state.get('version')!r} is not {STATE_VERSION}"]
    for d in sorted(state.get("parts", []), key=lambda d: d["index"]):
        try:
            world.spawn_part(d["id"], d["mesh"], pose_from_json(d["pose"]), mass=d.get("mass") or None,
                             friction=d.get("friction"), static=bool(d.get("static")), color=d.get("color"),
                             index=int(d["index"]))
        except (OSError, ValueError, KeyError) as e:
            problems.append(f"part {d.get('id')}: {e}")
    design, world.design = getattr(world, "design", None), None  # saved fastenings were judged when they were made
    try:
        for d in state.get("parts", []):
            for to in d.get("fastened_to", []):
                if d["id"] in world.parts and (to in ("world", "table") or to in world.parts):
                    try:
                        world.fasten(d["id"], to)
                    except (KeyError, ValueError) as e:
                        problems.append(f"fastening {d['id']} -> {to}: {e}")
    finally:
        world.design = design
    for name, a in state.get("arms", {}).items():
        if name not in world.arms:
            continue
        try:
            lim = world.cell.limits  # physics may have pushed a joint a hair past its limit
            world.set_joints(name, np.clip(np.asarray(a["positions"], float), lim.lower, lim.upper))
            world.set_gripper(name, float(a.get("gripper", 0.0)), teleport=True)
        except (KeyError, ValueError) as e:
            problems.append(f"arm {name}: {e}")
    return problems


def save_state(path: Path, state: dict[str, Any]) -> None:
    """Write atomically: a crash mid-write leaves the previous state."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, path)


def load_state(path: Path) -> dict[str, Any] | None:
    try:
        state = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        log.warning("world state %s unreadable (%s): starting empty", path, e)
        return None
    return state if isinstance(state, dict) else None


def same_world(a: dict[str, Any] | None, b: dict[str, Any], tol: float = 1e-4) -> bool:
    """True when two states differ by less than `tol` in every number (saves rewriting a resting world)."""
    if a is None or len(a.get("parts", [])) != len(b.get("parts", [])):
        return False
    try:
        fa, fb = _flat(a), _flat(b)
    except TypeError:
        return False
    return len(fa) == len(fb) and all(x == y if not isinstance(x, float) else abs(x - y) < tol
                                      for x, y in zip(fa, fb))


def _flat(x: Any) -> list[Any]:
    if isinstance(x, dict):
        return [k for k in sorted(x)] + [v for k in sorted(x) for v in _flat(x[k])]
    if isinstance(x, (list, tuple)):
        return [v for e in x for v in _flat(e)]
    return [float(x) if isinstance(x, (int, float, np.floating)) and not isinstance(x, bool) else x]
