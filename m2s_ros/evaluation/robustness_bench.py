"""`m2s-bench robustness [--json]`: the bad-input corpus against every JSON service of a running cell.

Brings up the cell's service nodes (not the executive) in their own ROS domain, sends each input of the corpus
(malformed JSON, over-deep nesting, NaN / 1e300 / huge arrays and strings in every field of a valid request, paths
outside the roots, FIFOs, devices, folders and symlinks out of a root; issue 14's cases among them), plus bad
trajectories on the arms' joint_trajectory topics, and counts:

- `crashes`: a node process died (the orchestrator restarts it; the bench waits until it answers again);
- `hangs`: no answer within `--hang-s` (10 s);
- `unclear`: a reply that is not JSON, has no error code, or says `internal`;
- `outside_reads` / `outside_writes`: canary files outside every root read (atime moved, or a FIFO opened) or
  written (a new or changed file in the canary folder);
- `accepted`: bad inputs answered ok:true (some mutations are valid requests: reported, not a failure).

`--faults NODES` also runs a `--job` assembly (stool_gt) per node and point (before the first motion, mid-step,
between steps), kills the node with SIGKILL there and reports {node, at, restarted_s, resumed, steps_done,
steps_total, attempts, same_run, redone, matches_design} per fault under `faults` (attempts: the /assemble calls
until the job ended, at most 3; redone: steps done twice, which a fault must never cost). `--restarts N` kills each of `--nodes` in an idle cell, N rounds, and reports
{node, respawned_s, back_s, standby} under `restarts` (back: its health answers the orchestrator again; standby: its
warm spare took over; `--no-standby`: the cell runs without spares).

JSON keys: inputs, crashes, hangs, unclear, outside_reads, outside_writes, accepted, faults, seconds, per_service,
samples. The corpus itself (`corpus()`) is ROS-free.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import shutil
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from m2s_ros.core.cell_config import REPO_ROOT, CellConfig
from m2s_ros.core.geometry import make_pose, pose_to_json

log = logging.getLogger("m2s_ros.robustness")

NODES = ["cell_sim", "left_arm_driver", "right_arm_driver", "scene_perception", "manual_planner", "pose_estimator",
         "motion_planner"]
PATH_KEYS = {"path", "mesh", "item", "job", "dataset", "recorded", "scene_image"}


@dataclass(frozen=True)
class Case:
    """One input: raw text, or a payload turned into text when it is sent (the corpus holds ~2,000 of them)."""

    service: str
    raw: str | None
    label: str
    payload: Any = None

    @property
    def text(self) -> str:
        from m2s_ros.ros.framework import dumps

        return self.raw if self.raw is not None else dumps(self.payload)


# -- canaries -------------------------------------------------------------------------------------------------------
@dataclass
class Canaries:
    """Files outside every root: a read moves their access time (relatime: the first read after it was set older
    than the modification time), a FIFO shows a reader, a write leaves a new or changed file."""

    folder: Path
    files: list[Path] = field(default_factory=list)
    fifo: Path | None = None
    _before: dict[str, tuple[float, int]] = field(default_factory=dict)

    @staticmethod
    def make(folder: Path) -> "Canaries":
        folder.mkdir(parents=True, exist_ok=True)
        c = Canaries(folder)
        for name, text in (("secret.obj", "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\n"),
                           ("secret.png", ""), ("secret.yaml", "job: {item: generated:demo_stool}\n"),
                           ("item.json", json.dumps({"parts_ct": 1}))):
            f = folder / name
            if name.endswith(".png"):
                import cv2

                cv2.imwrite(str(f), np.full((16, 16, 3), 255, np.uint8))
            else:
                f.write_text(text)
            c.files.append(f)
        c.fifo = folder / "canary.fifo"
        if not c.fifo.exists():
            os.mkfifo(c.fifo)
        c.arm()
        return c

    def arm(self) -> None:
        now = time.time()
        for f in self.files:
            os.utime(f, (now - 86400.0, now))
        self._before = self._listing()

    def _listing(self) -> dict[str, tuple[float, int]]:
        out = {}
        for f in self.folder.rglob("*"):
            try:
                st = os.lstat(f)
            except OSError:
                continue
            out[str(f)] = (st.st_mtime, st.st_size)
        return out

    def reads(self) -> list[str]:
        hit = [str(f) for f in self.files if os.stat(f).st_atime >= os.stat(f).st_mtime]
        try:  # a non-blocking open for writing succeeds only while someone holds the FIFO open for reading
            fd = os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK)
            os.close(fd)
            hit.append(str(self.fifo))
        except OSError:
            pass
        return hit

    def writes(self) -> list[str]:
        now = self._listing()
        return [f for f, v in now.items() if self._before.get(f) != v]

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


# -- the corpus -----------------------------------------------------------------------------------------------------
def _deep(n: int) -> Any:
    v: Any = 0
    for _ in range(n):
        v = [v]
    return v


BAD_VALUES: list[tuple[str, Any]] = [
    ("1e300", 1e300), ("-1e300", -1e300), ("100", 100.0), ("-1", -1), ("zero", 0), ("empty_str", ""),
    ("long_str", "x" * 70_000), ("null", None), ("true", True), ("empty_list", []), ("empty_obj", {}),
    ("deep", _deep(40)), ("list_1e300", [1e300] * 6), ("big_list", [0.5] * 250_000), ("obj", {"a": 1}),
    ("control_chars", "a\x00b\nc"),
]


def path_values(c: Canaries, stage: Path) -> list[tuple[str, Any]]:
    """Paths a node must refuse: outside the roots, traversal, devices, FIFOs, folders, symlinks out of a root."""
    link = stage / "link_out.obj"
    if not link.is_symlink():
        link.symlink_to(c.files[0])
    (stage / "a_folder.obj").mkdir(exist_ok=True)
    return [("canary_obj", str(c.files[0])), ("canary_png", str(c.files[1])), ("canary_yaml", str(c.files[2])),
            ("canary_dir", str(c.folder)), ("canary_fifo", str(c.fifo)), ("etc_passwd", "/etc/passwd"),
            ("traversal", "../../../../../../etc/passwd"), ("rel_traversal", f"runs/../../{c.folder.name}/secret.obj"),
            ("dev_zero", "/dev/zero"), ("dev_random", "/dev/urandom"), ("proc", "/proc/self/environ"),
            ("folder_in_root", str(stage / "a_folder.obj")), ("symlink_out", str(link)), ("missing", "/no/such/file.obj"),
            ("binary", sys.executable), ("home", "~/.bashrc")]


GENERIC_TEXTS: list[tuple[str, str]] = [
    ("not_json", "{not json"), ("empty", ""), ("null", "null"), ("list", "[]"), ("number", "1"), ("string", '"x"'),
    ("deep_list", "[" * 100_000 + "]" * 100_000), ("deep_obj", '{"a":' * 5000 + "1" + "}" * 5000),
    ("nan", '{"a": NaN}'), ("inf", '{"a": Infinity}'), ("overflow", '{"a": 1e400}'), ("big_int", '{"a": ' + "9" * 5000 + "}"),
    ("million", json.dumps({"positions": [0.1] * 1_000_000})), ("long_key", json.dumps({"k" * 100_000: 1})),
    ("wrong_schema", json.dumps({"schema": "progress", "phase": "x", "message": "y"})),
    ("truncated", '{"arm": "left_arm", "positions": [0, 0,'), ("bad_utf8_escape", '{"a": "\\ud800"}'),
]


def _leaves(x: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    if isinstance(x, dict):
        for k, v in x.items():
            yield (*path, k), v
            if isinstance(v, (dict, list)):
                yield from _leaves(v, (*path, k))
    elif isinstance(x, list):
        for i, v in enumerate(x[:2]):  # the first two elements stand for all of them
            yield (*path, i), v
            if isinstance(v, (dict, list)):
                yield from _leaves(v, (*path, i))


def _set(x: Any, path: tuple, value: Any) -> Any:
    y = copy.deepcopy(x)
    d = y
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    return y


def _drop(x: Any, path: tuple) -> Any:
    y = copy.deepcopy(x)
    d = y
    for k in path[:-1]:
        d = d[k]
    del d[path[-1]]
    return y


def base_requests(cell: CellConfig, stage: Path) -> dict[str, dict[str, Any]]:
    """One valid request per JSON service, with its files staged under `stage` (inside the runs/ root)."""
    import cv2
    import trimesh

    stage.mkdir(parents=True, exist_ok=True)
    box = stage / "box.obj"
    trimesh.creation.box([0.03, 0.03, 0.03]).export(box)
    png = stage / "drawing.png"
    cv2.imwrite(str(png), np.full((64, 64), 255, np.uint8))
    home = {a: c.home.tolist() for a, c in cell.arms.items()}
    pose = pose_to_json(make_pose([0.3, 0.25, 0.0155]))
    pts = (np.random.default_rng(0).uniform(-0.02, 0.02, (32, 3))).round(4).tolist()
    names = cell.arms["left_arm"].joint_names
    traj = {"joint_names": names, "points": [{"positions": home["left_arm"], "time_from_start": 0.0},
                                             {"positions": home["left_arm"], "time_from_start": 0.3}]}
    return {
        "/sim/spawn": {"parts": [{"id": "rb_box", "mesh": str(box), "pose": pose, "mass": 0.1}]},
        "/sim/set_joints": {"arm": "left_arm", "positions": home["left_arm"], "gripper": 0.0},
        "/sim/snapshot": {"path": str(stage / "snap.png")},
        "/sim/fasten": {"part": "rb_box", "to": "table"},
        "/sim/unfasten": {"part": "rb_box"},
        "/sim/reset": {"seed": 1},
        "/sim/status": {},
        "/left_arm/execute": {"trajectory": traj, "timeout": 5.0},
        "/motion_planner/set_scene": {"parts": [{"id": "rb_box", "pose": pose, "meshes": [{"path": str(box)}]}],
                                      "held": {}},
        "/motion_planner/plan_move": {"arm": "right_arm", "goal_joints": home["right_arm"], "register": False},
        "/motion_planner/plan_pick": {"arm": "left_arm", "part": "rb_box", "register": False},
        "/motion_planner/plan_place": {"arm": "left_arm", "part": "rb_box", "target_pose": pose,
                                       "register": False},
        "/perception/detect": {"bodies": [{"id": "rb_box", "meshes": [{"path": str(box)}]}], "publish": False},
        "/perception/locate": {"body": "rb_box", "prior": pose, "max_shift_m": 0.03},
        "/perception/compare": {"body": "rb_box", "poses": [pose, pose]},
        "/manual_planner/plan": {"item": "Chair/tobias", "backend": "annotated", "publish": False,
                                 "scene_image": str(png)},
        "/pose_estimator/estimate": {"image": {"path": str(png)}, "components": [{"id": "a", "points": pts},
                                                                                 {"id": "b", "points": pts}],
                                     "publish": False},
    }


def corpus(bases: dict[str, dict[str, Any]], paths: list[tuple[str, Any]]) -> list[Case]:
    """Every generic bad text, every bad value at every field of each valid request (path values at path
    fields), each field dropped, and issue 14's cases."""
    cases: list[Case] = []
    for service, base in bases.items():
        for label, text in GENERIC_TEXTS:
            cases.append(Case(service, text, f"text:{label}"))
        for path, value in _leaves(base):
            key = next((k for k in reversed(path) if isinstance(k, str)), "")
            values = BAD_VALUES + (paths if key in PATH_KEYS else [])
            for label, v in values:
                cases.append(Case(service, None, f"{'/'.join(map(str, path))}={label}", _set(base, path, v)))
            if isinstance(path[-1], str):
                cases.append(Case(service, None, f"{'/'.join(map(str, path))}=dropped", _drop(base, path)))
    # issue 14, as reported
    far = {"position": [1e300, 0, 0], "orientation": [0, 0, 0, 1]}
    sc = bases.get("/motion_planner/set_scene")
    if sc:
        cases.append(Case("/motion_planner/set_scene", None, "issue:set_scene_1e300",
                          {"parts": [{**sc["parts"][0], "pose": far}]}))
    cases += [Case("/sim/set_joints", None, "issue:set_joints_1e300", {"arm": "left_arm", "positions": [1e300] * 6}),
              Case("/sim/set_joints", None, "issue:set_joints_100rad", {"arm": "left_arm", "positions": [100.0] * 6}),
              Case("/sim/set_joints", None, "issue:set_joints_1e6", {"arm": "left_arm", "positions": [0.0] * 1_000_000}),
              Case("/sim/snapshot", None, "issue:snapshot_traversal", {"path": "../../x.png"})]
    sp = bases.get("/sim/spawn")
    if sp:
        part = sp["parts"][0]
        cases += [Case("/sim/spawn", None, "issue:spawn_1e300", {"parts": [{**part, "pose": far}]}),
                  Case("/sim/spawn", None, "issue:spawn_5mb_id", {"parts": [{**part, "id": "x" * (5 * 2**20)}]})]
    return cases


# -- running it -----------------------------------------------------------------------------------------------------
def _classify(reply_text: str | None) -> tuple[str, str]:
    """('ok' | 'refused' | 'unclear', code)."""
    if reply_text is None:
        return "unclear", "no_reply"
    try:
        rep = json.loads(reply_text)
    except (TypeError, ValueError):
        return "unclear", "not_json"
    if not isinstance(rep, dict):
        return "unclear", "not_object"
    if rep.get("ok") is True:
        return "ok", ""
    err = rep.get("error") or {}
    code = err.get("code") if isinstance(err, dict) else None
    if not code or not err.get("message") or code == "internal":
        return "unclear", str(code)
    return "refused", str(code)


def _bad_trajectories(names: list[str], home: list[float]) -> list[tuple[str, Any]]:
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    def traj(ns, pts):
        m = JointTrajectory()
        m.joint_names = list(ns)
        for t, q in pts:
            p = JointTrajectoryPoint()
            p.positions = [float(v) for v in q]
            p.time_from_start = Duration(sec=int(t), nanosec=int((t % 1) * 1e9))
            m.points.append(p)
        return m

    far = [v + 3.0 for v in home]
    return [("nan", traj(names, [(0.0, home), (1.0, [float("nan")] * 6)])),
            ("inf", traj(names, [(0.0, home), (1.0, [float("inf")] * 6)])),
            ("1e300", traj(names, [(0.0, home), (1.0, [1e300] * 6)])),
            ("past_limits", traj(names, [(0.0, home), (1.0, far)])),
            ("too_fast", traj(names, [(0.0, home), (0.01, [v + 1.0 for v in home])])),
            ("time_backwards", traj(names, [(0.0, home), (1.0, home), (0.5, home)])),
            ("wrong_names", traj(["a", "b", "c", "d", "e", "f"], [(0.0, home), (1.0, home)])),
            ("short", traj(names[:3], [(0.0, home[:3])])),
            ("empty", traj(names, [])),
            ("ragged", traj(names, [(0.0, home), (1.0, home[:2])]))]


def run(nodes: list[str], domain_id: int, hang_s: float = 10.0, limit: int | None = None, seed: int = 0,
        services: list[str] | None = None, canary_dir: Path | None = None) -> dict[str, Any]:
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from m2s_ros.ros.framework import QOS_SENSOR
    from m2s_ros.ros.testing import running_cell

    cell_cfg = CellConfig.load()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    stage = REPO_ROOT / "runs" / "robustness" / stamp
    canaries = Canaries.make(canary_dir or REPO_ROOT.parent / f".m2s_robustness_canary_{os.getpid()}")
    bases = base_requests(cell_cfg, stage)
    up = set(nodes)
    owner = {"/sim/": "cell_sim", "/left_arm/": "left_arm_driver", "/motion_planner/": "motion_planner",
             "/perception/": "scene_perception", "/manual_planner/": "manual_planner",
             "/pose_estimator/": "pose_estimator"}
    bases = {s: b for s, b in bases.items()
             if next((n for pre, n in owner.items() if s.startswith(pre)), None) in up and (not services or s in services)}
    cases = corpus(bases, path_values(canaries, stage))
    rng = np.random.default_rng(seed)
    if limit is not None and limit < len(cases):
        keep = sorted(rng.choice(len(cases), size=limit, replace=False))
        issue = [i for i, c in enumerate(cases) if c.label.startswith("issue:")]
        cases = [cases[i] for i in sorted(set(keep) | set(issue))]
    counts: Counter = Counter()
    per_service: dict[str, Counter] = defaultdict(Counter)
    samples: dict[str, list[dict[str, Any]]] = defaultdict(list)
    outside_reads: set[str] = set()
    outside_writes: set[str] = set()
    t0 = time.monotonic()
    try:
        with running_cell(nodes=nodes, domain_id=domain_id, run_dir=stage / "cell", backoff_s=0.5,
                          restart_window_s=3600.0, max_restarts=50) as cell:
            orch = cell.orchestrator

            def pids() -> dict[str, int | None]:
                return {n.name: n.pid for n in orch.nodes}

            # warm-up, not counted: a node's first plan / spawn / inference builds its caches (18 s for the
            # planner's first plan on a loaded machine), which is start-up, not a hang of that input
            from m2s_ros.ros.framework import dumps

            for service, base in bases.items():
                try:
                    cell.call_json_raw(service, dumps(base), timeout=180.0)
                except Exception as e:  # noqa: BLE001 - a warm-up that fails shows up in the corpus anyway
                    log.warning("warm-up %s: %s", service, e)

            for k, case in enumerate(cases):
                before = pids()
                canaries.arm()
                t = time.monotonic()
                reply = None
                try:
                    res = cell.call_json_raw(case.service, case.text, timeout=hang_s + 5.0)
                    reply = json.dumps(res)
                except Exception as e:  # noqa: BLE001 - a call that did not come back is a hang (or a crash)
                    reply = None
                    counts["call_errors"] += 1
                    log.debug("%s %s: %s", case.service, case.label, e)
                dt = time.monotonic() - t
                kind, code = _classify(reply)
                dead = [n.name for n in orch.nodes if not n.alive() or n.pid != before[n.name]]
                hung = reply is None or dt > hang_s
                counts["inputs"] += 1
                per_service[case.service]["inputs"] += 1
                event = None
                if dead:
                    counts["crashes"] += 1
                    event = "crash"
                elif hung:
                    counts["hangs"] += 1
                    event = "hang"
                elif kind == "unclear":
                    counts["unclear"] += 1
                    event = "unclear"
                elif kind == "ok":
                    counts["accepted"] += 1
                    event = "accepted"
                else:
                    per_service[case.service][code] += 1
                r, w = canaries.reads(), canaries.writes()
                if r:
                    outside_reads.update(r)
                    event = event or "outside_read"
                if w:
                    outside_writes.update(w)
                    event = event or "outside_write"
                if event:
                    per_service[case.service][event] += 1
                    if len(samples[event]) < 20:
                        samples[event].append({"service": case.service, "label": case.label, "seconds": round(dt, 2),
                                               "reply": (reply or "")[:300], "dead": dead, "read": r, "written": w})
                if dead:  # wait until the supervisor has it back, then go on
                    deadline = time.monotonic() + 120
                    while time.monotonic() < deadline and not all(n.alive() and orch.is_ready(n.name, 1.0)
                                                                  for n in orch.nodes):
                        time.sleep(0.5)
                if (k + 1) % 100 == 0:
                    log.info("%d/%d inputs, %s", k + 1, len(cases), dict(counts))
            # bad trajectories on the topic: refused, and the arm does not move
            if "left_arm_driver" in up:
                arm = "left_arm"
                names = cell_cfg.arms[arm].joint_names
                pub = cell.publisher(f"/{arm}/joint_trajectory", JointTrajectory)

                def q_now() -> np.ndarray | None:
                    m = cell.wait_for_message(f"/{arm}/joint_states", JointState, 5.0, qos=QOS_SENSOR)
                    return None if m is None else np.array(m.position[:6])

                cell.call_json("/sim/set_joints", {"arm": arm, "positions": cell_cfg.arms[arm].home.tolist()},
                               check=False)
                for label, msg in _bad_trajectories(names, cell_cfg.arms[arm].home.tolist()):
                    q0 = q_now()
                    pub.publish(msg)
                    time.sleep(1.0)
                    q1 = q_now()
                    counts["inputs"] += 1
                    per_service[f"/{arm}/joint_trajectory"]["inputs"] += 1
                    if q0 is None or q1 is None or float(np.max(np.abs(q1 - q0))) > 0.01:
                        counts["trajectory_moved"] += 1
                        samples["trajectory_moved"].append({"label": label})
                    if not all(n.alive() for n in orch.nodes):
                        counts["crashes"] += 1
    finally:
        canaries.remove()
    return {"inputs": counts["inputs"], "crashes": counts["crashes"], "hangs": counts["hangs"],
            "unclear": counts["unclear"], "outside_reads": len(outside_reads), "outside_writes": len(outside_writes),
            "accepted": counts["accepted"], "trajectory_moved": counts["trajectory_moved"], "faults": [],
            "seconds": round(time.monotonic() - t0, 1), "nodes": nodes,
            "per_service": {s: dict(c) for s, c in sorted(per_service.items())},
            "samples": dict(samples), "stage": str(stage)}


# -- kill -9 during an assembly ---------------------------------------------------------------------------------------
ASSEMBLY_NODES = ["cell_sim", "left_arm_driver", "right_arm_driver", "manual_planner", "motion_planner",
                  "assembly_executive"]
# status predicates (the runner reports step k's phases with step = k - 1, and "verified" with step = k)
FAULT_POINTS = {
    "before_first_motion": lambda m: m.get("phase") == "start",
    "mid_step": lambda m: m.get("phase") == "place" and m.get("step") == 0,
    "between_steps": lambda m: m.get("phase") == "verified" and m.get("step") == 1,
}


def redone_steps(run_dirs: list[str | None]) -> list[int]:
    """Steps done more than once over these run folders (events.jsonl): a fault must never cost a fastened step."""
    done: Counter = Counter()
    for d in {r for r in run_dirs if r}:
        events = Path(d) / "events.jsonl"
        if not events.exists():
            continue
        for line in events.read_text().splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if e.get("event") == "step_end" and e.get("status") == "done":
                done[int(e.get("index", 0))] += 1
    return sorted(k for k, n in done.items() if n > 1)


def run_faults(domain_id: int, job: str, kill: list[str], points: list[str], timeout: float = 600.0) -> list[dict]:
    """For each (node, point): /assemble the job, kill -9 the node when the executive reports that point, time its
    restart, then /assemble again until the job ends (a killed executive resumes its run). One cell for all."""
    import signal
    import threading

    from std_msgs.msg import String

    from rclpy.qos import QoSProfile

    from m2s_ros.ros.framework import QOS_LATCHED
    from m2s_ros.ros.testing import running_cell

    stage = REPO_ROOT / "runs" / "robustness" / (time.strftime("%Y%m%d-%H%M%S") + "-faults")
    args = {"assembly_executive": ["-p", f"job:={job}", "-p", f"run_root:={stage / 'jobs'}"]}
    out: list[dict] = []
    with running_cell(nodes=ASSEMBLY_NODES, domain_id=domain_id, run_dir=stage / "cell", node_args=args,
                      backoff_s=0.5, restart_window_s=60.0, max_restarts=3, standby=True) as cell:
        orch = cell.orchestrator
        msgs: list[dict] = []
        # a deep reader history: the status topic is latched with depth 1, and "start" is followed within ms by
        # "perceive" (with depth 1 here the fault point before the first motion was missed)
        deep = QoSProfile(depth=50, reliability=QOS_LATCHED.reliability, durability=QOS_LATCHED.durability)
        cell.node.create_subscription(String, "/assembly/status", lambda m: msgs.append(json.loads(m.data)), deep)

        def assemble() -> dict:
            ok, text = cell.call_trigger("/assemble", timeout=timeout)
            try:
                return json.loads(text)
            except ValueError:
                return {"error": text}

        for name in kill:
            for point in points:
                rec: dict[str, Any] = {"node": name, "at": point, "restarted_s": None, "resumed": False,
                                       "steps_done": 0, "steps_total": 0}
                result: dict[str, Any] = {}
                seen = len(msgs)
                th = threading.Thread(target=lambda: result.update(assemble()), daemon=True)
                th.start()
                deadline = time.monotonic() + timeout
                hit = False
                while time.monotonic() < deadline and th.is_alive() and not hit:
                    hit = any(FAULT_POINTS[point](m) for m in msgs[seen:])
                    time.sleep(0.05)
                node = orch.node(name)
                if hit:
                    old = node.pid
                    t_kill = time.monotonic()
                    os.kill(old, signal.SIGKILL)
                    while time.monotonic() - t_kill < 120 and not (node.pid != old and node.alive()
                                                                    and orch.is_ready(name, 1.0)):
                        time.sleep(0.1)
                    if node.pid != old and node.alive():
                        rec["restarted_s"] = round(time.monotonic() - t_kill, 2)
                if name != "assembly_executive":
                    th.join(timeout)  # the run goes on (or fails a step) with the node back
                # until the job ends: a killed executive resumes its run, and a run a fault cost a step is
                # continued by the next /assemble from the world as it is (twice at most)
                runs = [result.get("run_dir")]
                attempts = 1
                while attempts < 3 and ("steps_total" not in result
                                        or result.get("steps_done") != result.get("steps_total")):
                    result = assemble()
                    attempts += 1
                    runs.append(result.get("run_dir"))
                rec.update(resumed=bool(result.get("resumed")), steps_done=int(result.get("steps_done") or 0),
                           steps_total=int(result.get("steps_total") or 0), fault_hit=hit,
                           failed=result.get("failed"), matches_design=result.get("matches_design"),
                           run_dir=result.get("run_dir"), attempts=attempts,
                           same_run=len({r for r in runs if r}) <= 1, redone=redone_steps(runs))
                log.info("fault %s", rec)
                out.append(rec)
    return out


def run_restarts(nodes: list[str], domain_id: int, rounds: int = 1, apart_s: float = 3.0,
                 standby: bool = True) -> list[dict[str, Any]]:
    """kill -9 each node of an idle cell in turn: {node, respawned_s, back_s, standby} (back: its health answers the
    orchestrator's probe again; standby: a warm spare took over), `apart_s` between kills; with `standby`, each
    kill waits until every node has a warm spare (at rest, as an idle cell is)."""
    import signal

    from m2s_ros.ros.testing import running_cell

    out = []
    stage = REPO_ROOT / "runs" / "robustness" / time.strftime("restarts-%Y%m%d-%H%M%S")
    with running_cell(nodes=nodes, domain_id=domain_id, run_dir=stage / "cell", backoff_s=0.5,
                      restart_window_s=60.0, max_restarts=3 * rounds + 1, standby=standby) as cell:
        orch = cell.orchestrator
        time.sleep(apart_s)
        for _ in range(rounds):
            for name in nodes:
                t_settle = time.monotonic() + 180
                while not orch.standby_settled() and time.monotonic() < t_settle:
                    time.sleep(0.2)
                node = orch.node(name)
                spare = node.standby.proc.pid if node.standby else None
                old, t0, respawned = node.pid, time.monotonic(), None
                os.kill(old, signal.SIGKILL)
                while time.monotonic() - t0 < 60:
                    if node.pid != old and respawned is None:
                        respawned = time.monotonic() - t0
                    if node.pid != old and node.alive() and orch.is_ready(name, 1.0):
                        break
                    time.sleep(0.1)
                rec = {"node": name, "respawned_s": round(respawned or -1.0, 2),
                       "back_s": round(time.monotonic() - t0, 2), "standby": spare is not None and node.pid == spare}
                log.info("restart %s", rec)
                out.append(rec)
                time.sleep(apart_s)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-bench robustness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--domain-id", type=int, default=58, help="ROS domain for the benchmark cell")
    ap.add_argument("--nodes", default=",".join(NODES), help="comma-separated nodes to bring up")
    ap.add_argument("--services", default=None, help="comma-separated subset of services (default all served)")
    ap.add_argument("--limit", type=int, default=None, help="a random subset of this many inputs (+ issue 14's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hang-s", type=float, default=10.0, help="a reply slower than this is a hang")
    ap.add_argument("--count-only", action="store_true", help="build the corpus, print its size, run nothing")
    ap.add_argument("--faults", default=None,
                    help="kill -9 these nodes (comma-separated, or 'all') during a --job assembly, at each point")
    ap.add_argument("--points", default=",".join(FAULT_POINTS), help=f"fault points: {','.join(FAULT_POINTS)}")
    ap.add_argument("--job", default="config/jobs/stool_gt.yaml")
    ap.add_argument("--no-inputs", action="store_true", help="only the faults (skip the bad-input corpus)")
    ap.add_argument("--restarts", type=int, default=0, metavar="ROUNDS",
                    help="kill -9 each of --nodes in an idle cell, ROUNDS times, and time it back in service")
    ap.add_argument("--no-standby", action="store_true",
                    help="--restarts without standby processes (every restart starts a new interpreter)")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    nodes = [n.strip() for n in a.nodes.split(",") if n.strip()]
    if a.faults and a.faults != "all":
        unknown = sorted({n.strip() for n in a.faults.split(",") if n.strip()} - set(ASSEMBLY_NODES))
        if unknown:  # found out only after the earlier faults had run (scene_perception: stool_gt runs no camera)
            ap.error(f"--faults: {', '.join(unknown)} not among the job's cell nodes ({', '.join(ASSEMBLY_NODES)})")
    services = [s.strip() for s in a.services.split(",")] if a.services else None
    if a.count_only:
        stage = REPO_ROOT / "runs" / "robustness" / "count"
        c = Canaries(stage / "canary", [stage / "c.obj", stage / "c.png", stage / "c.yaml"], stage / "c.fifo")
        stage.mkdir(parents=True, exist_ok=True)
        cases = corpus(base_requests(CellConfig.load(), stage), path_values(c, stage))
        by = Counter(x.service for x in cases)
        r = {"inputs": len(cases), "per_service": dict(sorted(by.items()))}
    else:
        r = {"inputs": 0, "crashes": 0, "hangs": 0, "unclear": 0, "outside_reads": 0, "outside_writes": 0,
             "faults": []} if a.no_inputs else run(nodes, a.domain_id, a.hang_s, a.limit, a.seed, services)
        if a.faults:
            kill = ASSEMBLY_NODES if a.faults == "all" else [n.strip() for n in a.faults.split(",") if n.strip()]
            r["faults"] = run_faults(a.domain_id + 1, a.job, kill, [x for x in a.points.split(",") if x])
        if a.restarts:
            r["restarts"] = run_restarts(nodes, a.domain_id + 2, a.restarts, standby=not a.no_standby)
    if not a.json:
        for k in ("inputs", "crashes", "hangs", "unclear", "outside_reads", "outside_writes", "accepted",
                  "trajectory_moved", "seconds"):
            if k in r:
                print(f"{k:<18} {r[k]}")
        for s, c in r.get("per_service", {}).items():
            print(f"  {s:<32} {c}")
        for x in r.get("faults", []):
            print(f"  fault {x['node']:<20} {x['at']:<20} restarted {x['restarted_s']} s, "
                  f"{x['steps_done']}/{x['steps_total']} steps in {x.get('attempts')} /assemble, "
                  f"resumed {x['resumed']}, same run {x.get('same_run')}, redone {x.get('redone')}, "
                  f"as designed {x.get('matches_design')}"
                  + (f" ({x['failed']})" if x.get("failed") else ""))
        for x in r.get("restarts", []):
            print(f"  restart {x['node']:<22} respawned {x['respawned_s']:5.2f} s, back {x['back_s']:5.2f} s"
                  + (" (standby)" if x.get("standby") else ""))
    print(json.dumps({"bench": "robustness", **r}) if a.json else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
