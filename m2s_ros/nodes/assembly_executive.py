"""Node `assembly_executive`: `/assemble` runs the configured job end to end and records the run.

Thin: job preparation, the step loop and the report live in m2s_ros.core.assembly (identical parts, the
simulator's names for them and its insertion errors in core/assembly/identity.py); this node only implements the
runner's CellPort over the other nodes' services and publishes progress.

Parameters (PARAMS below; `m2s param describe assembly_executive NAME`): `job` and `run_root` may be set at run
time (`m2s param set`, applied from the next `/assemble`) and are kept in the cell's run folder, so a restarted node
gets them back; `cell_backend` is read at start-up.
"""
from __future__ import annotations

import json
import os
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseArray
from sensor_msgs.msg import Image
from std_srvs.srv import SetBool, Trigger

from m2s_ros.core.assembly import identity
from m2s_ros.core.assembly.identity import off_target_details
from m2s_ros.core.assembly.job import Job
from m2s_ros.core.assembly.prepare import PreparedJob, prepare_job, step_images_for_graph
from m2s_ros.core.assembly.run_record import RunRecord
from m2s_ros.core.assembly.runner import AssemblyRunner, Body, Cancelled, StepFailure, absorbed
from m2s_ros.core.planning.grasps import loosening_shift
from m2s_ros.core.cell_config import REPO_ROOT
from m2s_ros.core.geometry import pose_from_json, pose_to_json
from m2s_ros.core.perception import imaging
from m2s_ros.core.sim.layout import reachable_region
from m2s_ros.ros.framework import QOS_LATCHED, JsonServiceError, M2SNode, ParamSpec, pose_array, run_node

# motion-planner failure codes -> the run report's reasons
_PLAN_REASONS = {"no_ik": "no_ik", "start_in_collision": "no_path", "goal_in_collision": "no_path",
                 "timeout": "no_path", "no_path": "no_path", "no_grasp": "no_grasp"}

# Declared parameters: the defaults live here, config/cell.yaml (or -p) only overrides them. `job` and `run_root` are
# live and persisted in the cell's run folder (PERSISTED); not in cell.yaml: a node section there would win over -p.
PARAMS = (
    ParamSpec("job", "stool", "the job to run: a job YAML path, or a name under config/jobs/; read again by every "
              "/assemble", live=True),
    ParamSpec("run_root", "", "folder of the run records (empty: runs/jobs in the repository); applies from the "
              "next /assemble", live=True),
    ParamSpec("resume_failed", True, "a run that ended failed in this bring-up of the cell is continued by the next "
              "/assemble of the same job, from the world as it is (parts seen again, fastened steps kept); false: "
              "the next /assemble starts afresh (on the simulator, a new table)", live=True),
    ParamSpec("cell_backend", "sim", "sim: the simulator judges insertions; anything else (hardware): an operator "
              "confirms each one on /assembly/confirm"),
    ParamSpec("guarded_insertion", False, "execute insertions guarded (the driver stops where the part meets "
              "resistance, contact_torque / contact_error) instead of pressing on to the target; off by default: on "
              "the simulated cell it also stops on the loaded arm's own torque and lag changes (docs/RESULTS.md)",
              live=True),
    ParamSpec("look_in_hand", True, "after each lift, look for the held part with the camera (/perception/locate) "
              "and plan its place from where it sits in the hand: the grasp moves it and perception had it a few mm "
              "off; not seen or not confirmed: the planned grasp is kept", live=True),
    ParamSpec("above_target_max_turn", 2.0, "deg: at the end of the carry, above its target, the held part is looked "
              "at again (look_in_hand); turned in the hand further than this since the lift (it met something on the "
              "way), its insertion is planned again from the grasp as seen", range=(0.2, 45.0), live=True),
    ParamSpec("in_hand_max_shift", 0.008, "m: a part seen in the hand further than this from where the pick put it "
              "has slipped: it is set back down where it lay and picked again (once)", range=(0.001, 0.05),
              live=True),
    ParamSpec("in_hand_keep_shift", 0.03, "m: a part seen off again after it was set back and picked again is held "
              "as seen, its place planned from there, up to this far from where the pick put it: the same offset "
              "twice is where perception had it on the table, not a slip (a leg behind the stool's seat: 14 then "
              "10 mm); 0: never", range=(0.0, 0.05), live=True),
    ParamSpec("insertion_search_step", 0.007, "m between the tries of the insertion search: a part the world does "
              "not take is backed off and inserted again at offsets across the insertion axis (rings of 6, 12, ...), "
              "as a compliant insertion finds its hole; only the world's yes or no is used. 0: no search",
              range=(0.0, 0.02), live=True),
    ParamSpec("insertion_search_rings", 3, "rings of the insertion search (1 + 6 + 12 + 18 tries with 3: out to "
              "21 mm, which with the world's 10 mm capture reaches a slot 31 mm off; the main job's estimate put a "
              "leg 25.6 mm off, past the 2 rings' reach)", range=(0, 4), live=True),
    ParamSpec("insertion_search_layers", 1, "the insertion search's centre and rings again this many times, each "
              "insertion_search_step lower: the insertion stops at its target, and one too high leaves the part above "
              "its slot (a box slat 10 mm high was refused at every level offset)", range=(0, 3), live=True),
    ParamSpec("estimate_timeout", 600.0, "s the executive waits for a step's poses: the drawing search takes 10-160 "
              "CPU s a step, its budget (the pose_estimator's search_budget_s, 180 s) bounds it, and a loaded 2-core "
              "machine doubles the wall time (a box step at load 20 passed 300 s)", range=(10.0, 3600.0), live=True),
    ParamSpec("insertion_backoff", 0.01, "m the part is backed off its mate between tries of the insertion search",
              range=(0.002, 0.05), live=True),
    ParamSpec("refusal_look_backoff", 0.08, "m: before the insertion search's first try the refused part is backed "
              "off its mate this far along the insertion axis and looked at there, clear of its mates (pressed on the "
              "seat the look was not clear enough to act on: fitness 0.84-0.92 against 0.98 backed off); a part "
              "seen turned in the hand is searched for with the grasp as seen; 0: looked at where it was refused", range=(0.0, 0.1), live=True),
)
ABOVE_MIN_POINTS = 1000  # a look above the target is acted on only with this many points explained ...
ABOVE_MIN_FITNESS = 0.97  # ... and this fitness (looks after a lift: 1300-7200 points, fitness >= 0.975)
# idempotent requests are sent again when their reply is this late (s): a killed node loses the requests it held,
# and the restarted one answers the next (a set_scene takes well under 1 s, a plan a few, a detection up to ~30 s)
RESEND_S = {"/motion_planner/set_scene": 5.0, "/motion_planner/plan_pick": 20.0, "/motion_planner/plan_place": 20.0,
            "/motion_planner/plan_move": 20.0, "/perception/detect": 60.0, "/perception/locate": 15.0,
            "/perception/compare": 15.0, "/sim/status": 2.0}
PERSISTED = ("job", "run_root")  # run-time settings a restarted node gets back (crash-only)


class RosCellPort:
    """The runner's view of the cell, over ROS services (sim or hardware)."""

    # the world judges every insertion: the simulator against the item's design, an operator on hardware
    judges_insertion = True

    def __init__(self, node: "AssemblyExecutive", prepared: PreparedJob, record: RunRecord):
        self.node, self.prepared, self.record = node, prepared, record
        self.job = prepared.job
        self.hardware = node.hardware
        self.poses: dict[str, np.ndarray] = {}  # last known world pose per body id
        self.bodies: dict[str, Body] = {}
        # detect requests of this run, numbered on in the run record (a resumed run adds to them)
        self._captures = len(list(record.path("steps").glob("detect_*.json")))
        self.retreat: dict[str, dict] = {}
        self.placed_grasp: dict[str, dict | None] = {}  # arm -> the grasp its last place was planned with
        self.inserted_at: dict[str, tuple[str, np.ndarray, bool]] = {}  # arm -> (body, its last place's target, looked)
        self.held: dict[str, str] = {}
        self._plans: dict[str, tuple[str, dict, dict]] = {}  # body -> (arm, pick plan, place plan)
        self.mating: dict[str, list[str]] = {}  # body -> bodies it may touch at its target (the step's base)
        self.expected: dict[str, np.ndarray] = {}  # where each body should be seen next
        self.equivalence: list[list[int]] = []  # groups of identical parts (from the graph)
        self.arm_of: dict[str, str] = {}  # body -> the arm that picked it
        self.sim_ids: dict[str, str] = {}  # body -> the simulator's name for it (sim only)
        self.fastened: list[list[str]] = []  # simulator part pairs fastened so far
        self.clamped: dict[str, str] = {}  # base body -> its sim part clamped to the table
        self.seen_in_hand: dict[str, np.ndarray] = {}  # body -> T_world_body seen after the lift (look_in_hand)
        self.set_back: set[str] = set()  # bodies set back down after a slip: the next pick's look may keep them
        self._last_shift_mm = 0.0  # the last look in the hand's loosening shift
        self._scene: tuple[str | None, dict[str, Any]] | None = None  # (planner's scene_id, the scene last set)

    # -- helpers --------------------------------------------------------------------------------------------------
    def _json(self, service: str, payload: dict[str, Any], timeout: float = 30.0, served_by: str | None = None
              ) -> dict[str, Any]:
        """`served_by`: the node serving a request that must not be sent twice (a motion): when the orchestrator
        sees it die or restart meanwhile, the wait ends (`server_lost`) instead of running out its timeout."""
        client = self.node.json_client_cached(service)
        resends = client.resends
        rep = client.call(payload, timeout=timeout, resend_s=RESEND_S.get(service),
                          abort=self.node.death_watch(served_by) if served_by else None)
        if client.resends > resends:  # unanswered (its node was killed or slow): answered after being sent again
            self.record.event("request_resent", service=service, times=client.resends - resends)
        if service.startswith("/motion_planner/plan_") and self._scene is not None \
                and rep.get("scene_id") != self._scene[0]:
            # the planner restarted after the scene was set and planned in an empty world: set it again, plan again
            self.record.event("planner_scene_resent", service=service, planned_in=rep.get("scene_id"),
                              was=self._scene[0])
            self._send_scene(self._scene[1])
            rep = client.call(payload, timeout=timeout, resend_s=RESEND_S.get(service))
        return rep

    def _send_scene(self, scene: dict[str, Any]) -> None:
        rep = self._json("/motion_planner/set_scene", scene, timeout=20.0)
        self._scene = (rep.get("scene_id"), scene)

    def _body_json(self, b: Body, collision: bool = False) -> dict[str, Any]:
        """A body's meshes for perception, or (`collision`) the meshes the simulator collides with, for planning: an
        open frame is its convex pieces, not its hull (SUNDVIK's side frame as one hull left no room inside it for
        the finger of a grasp across its bar)."""
        path = self.prepared.collision_path if collision else self.prepared.mesh_path
        return {"id": b.id, "meshes": [{"path": str(path(p)), "pose": pose_to_json(b.offsets[p])} for p in b.parts]}

    @staticmethod
    def _trajectory(plan: dict[str, Any], name: str) -> dict[str, Any] | None:
        """The trajectory of a motion planner reply's segment `name` (msg_schemas/plan_result.json), or None."""
        return next((s["trajectory"] for s in plan["segments"] if s["name"] == name and "trajectory" in s), None)

    def _move(self, arm: str, plan: dict[str, Any]) -> None:
        """Execute a plan_move reply (nothing to do when the arm is there already)."""
        traj = self._trajectory(plan, "move")
        if traj and len(traj["points"]) > 1:
            self._execute(arm, traj)

    def _go(self, arm: str, goal: Any) -> None:
        """plan_move to joint `goal` and execute it. A plan from a start the arm has already left (the planner's joint
        state lagging on a loaded machine) is refused by the driver as discontinuous: planned again once."""
        for attempt in (0, 1):
            plan = self._json("/motion_planner/plan_move", {"arm": arm, "goal_joints": list(goal)}, timeout=60.0)
            try:
                self._move(arm, plan)
                return
            except StepFailure as e:
                if attempt or "trajectory_discontinuity" not in e.message:
                    raise
                self.record.event("move_replanned", arm=arm, reason=e.message)
                time.sleep(1.0)

    def _execute(self, arm: str, trajectory: dict[str, Any], guarded: bool = False, phase: str = "move"
                 ) -> dict[str, Any]:
        """Run a trajectory on `arm`; `guarded` (an insertion): the arm stops and holds where it meets resistance.
        `phase` (carry, insert, ...) names the move in a failure."""
        req: dict[str, Any] = {"trajectory": trajectory}
        if guarded:
            req["guarded"] = True
        try:
            return self._json(f"/{arm}/execute", req, timeout=120.0, served_by=f"{arm}_driver")
        except JsonServiceError as e:
            if self.node.cancel_requested():
                raise Cancelled() from e
            # kept for diagnosis: what the arm was asked to follow, and what the world says it pressed on
            touched = self._touching(arm)
            self.record.path(f"failed_trajectory_{arm}.json").write_text(json.dumps(
                {"arm": arm, "phase": phase, "error": {"code": e.code, "message": e.message}, "contacts": touched,
                 "trajectory": trajectory}))
            seen = "; ".join(f"{c['link']} on {c['touches']} ({c['force_n']:.0f} N)" for c in touched[:2])
            raise StepFailure("execution_failed", f"{arm} ({phase}): {e.code}: {e.message}"
                              + (f"; pressing: {seen}" if seen else "")) from e

    def _execute_joined(self, arm: str, trajectory: dict[str, Any] | None, phase: str) -> None:
        """A segment that follows another of the same plan: when the driver refuses it because the arm is not where
        it starts (the segment before ended elsewhere), the arm is moved there on a planned path, once, and it runs."""
        if not trajectory:
            return
        try:
            self._execute(arm, trajectory, phase=phase)
        except StepFailure as e:
            if "trajectory_discontinuity" not in e.message:
                raise
            self.record.event("segment_rejoined", arm=arm, phase=phase, reason=e.message)
            self._go(arm, trajectory["points"][0]["positions"])
            self._execute(arm, trajectory, phase=phase)

    def _touching(self, arm: str) -> list[dict[str, Any]]:
        """The simulator's contacts of `arm` now (none on hardware, or when the simulator does not answer)."""
        if self.hardware:
            return []
        try:
            return list((self._json("/sim/status", {}, timeout=5.0).get("contacts") or {}).get(arm, []))
        except JsonServiceError:
            return []

    def _gripper(self, arm: str, close: bool) -> None:
        req = SetBool.Request()
        req.data = close
        # open or close is idempotent: sent again when unanswered (a driver killed with the request lost it)
        res = self.node.call_service(SetBool, f"/{arm}/gripper", req, timeout=15.0, resend_s=4.0)
        if not res.success:
            raise StepFailure("gripper_failed", f"{arm}: {res.message}")

    def _drop_absorbed(self) -> None:
        """Bodies merged into a subassembly are no bodies now (the runner grows the base's Body in place)."""
        for gone in absorbed(self.bodies.values()):
            for d in (self.bodies, self.poses, self.expected):
                d.pop(gone, None)

    def _set_scene(self, held: dict[str, str] | None = None, at: dict[str, np.ndarray] | None = None) -> None:
        """The planner's scene from the last known poses; `at` moves bodies for a what-if plan."""
        self._drop_absorbed()
        bodies = []
        poses = {**self.poses, **(at or {})}
        for b in self.bodies.values():
            if b.id in poses:
                bodies.append({**self._body_json(b, collision=True), "pose": pose_to_json(poses[b.id])})
        scene = {"parts": bodies, "held": held or self.held}
        self.record.path("planning_scene.json").write_text(json.dumps(scene))  # the last scene, for debugging
        self._send_scene(scene)

    # -- CellPort ---------------------------------------------------------------------------------------------------
    def locate(self, bodies: list[Body]) -> dict[str, np.ndarray]:
        for b in bodies:
            self.bodies[b.id] = b
        self._drop_absorbed()
        if self.job.perception == "oracle":
            truth = self.node.sim_part_poses(timeout=5.0)
            out = {b.id: truth[b.id] for b in bodies if b.id in truth}
        else:
            try:
                # where each body was last seen or put: a hypothesis for perception besides the image's own
                specs = [{**self._body_json(b), **({"expected": pose_to_json(self.expected[b.id])}
                                                   if b.id in self.expected else {})} for b in bodies]
                # a capture that must search for a part it cannot see (a slat fastened edge-on) took 62 s on 2 cores
                rep = self._json("/perception/detect", {"bodies": specs}, timeout=180.0)
                # what perception was asked and answered, in the run record (replayable offline, as the estimates)
                self._captures += 1
                dump = self.record.path(f"steps/detect_{self._captures:03d}.json")
                dump.parent.mkdir(parents=True, exist_ok=True)
                dump.write_text(json.dumps({"request": {"bodies": specs}, "reply": rep}))
            except JsonServiceError as e:
                raise StepFailure("perception_failed", f"{e.code}: {e.message}") from e
            out = {p["id"]: pose_from_json(p["pose"]) for p in rep.get("parts", []) if p.get("pose")}
            # perception cannot tell identical parts apart: keep each one's identity by where it is expected
            out = identity.resolve_identities(
                out, self.expected, self.equivalence, self.prepared.item.meshes,
                single=[b.id for b in self.bodies.values() if len(b.parts) == 1])
            out = self._unjumped(bodies, out)
        self.poses.update(out)
        self.expected.update(out)
        return out

    def _unjumped(self, bodies: list[Body], seen: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A body detected far from where it was last seen or put (two boards of one size can trade clusters: the
        box's bottom, half hidden by its end panel, took the other panel's place in its rack) keeps its expected
        pose when, on one image, that explains the image at least as well as the detection."""
        out = dict(seen)
        by_id = {b.id: b for b in bodies}
        for bid, far in identity.jumped(bodies, seen, self.expected, self.prepared.item.meshes).items():
            scores = self.compare(by_id[bid], [self.expected[bid], seen[bid]])
            if not scores:
                continue
            kept = identity.hypothesis_holds(*scores)
            self.record.event("detection_jump", body=bid, jump_mm=round(1e3 * far, 1), kept_expected=kept,
                              score_expected=round(scores[0]["score"], 1), score_detected=round(scores[1]["score"], 1))
            if kept:
                out[bid] = self.expected[bid].copy()
        return out

    def compare(self, body: Body, poses: list[np.ndarray]) -> list[dict[str, Any]] | None:
        """How well `body` at each pose explains one depth image (perception's score, no fitting); None in oracle
        mode or when perception cannot say."""
        if self.job.perception == "oracle":
            return None
        try:
            rep = self._json("/perception/compare", {"body": body.id, "poses": [pose_to_json(T) for T in poses]},
                             timeout=60.0)
        except JsonServiceError as e:
            self.record.event("compare_failed", body=body.id, reason=f"{e.code}: {e.message}")
            return None
        return list(rep["scores"])

    def expect(self, body_id: str, T_world: np.ndarray) -> None:
        """Where the body is now by what the cell did to it (set down, fastened): perception's hypothesis next time,
        and the planning scene's pose until it is seen again."""
        self.expected[body_id] = T_world.copy()
        self.poses[body_id] = T_world.copy()

    def estimate(self, step_index: int, image: Path, clouds: dict[str, np.ndarray],
                 equivalence: list[list[str]], bodies: dict[str, Any] | None = None
                 ) -> dict[str, tuple[np.ndarray, ...]]:
        def component(cid: str, pts: np.ndarray) -> dict[str, Any]:
            c: dict[str, Any] = {"id": cid, "points": np.asarray(pts, float).round(5).tolist()}
            if bodies and cid in bodies:  # the drawing search renders the body's own meshes
                b = bodies[cid]
                c["meshes"] = [{"path": str(self.prepared.mesh_path(p)), "pose": pose_to_json(b.offsets[p])}
                               for p in b.parts]
            return c

        req = {"image": {"path": str(image)}, "frame": f"manual_step_{step_index}",
               "components": [component(cid, pts) for cid, pts in clouds.items()], "equivalence": equivalence}
        try:
            rep = self._json("/pose_estimator/estimate", req, timeout=float(self.node.estimate_timeout))
        except JsonServiceError as e:
            raise StepFailure("estimate_failed", f"{e.code}: {e.message}") from e
        # what the estimator was asked and answered, in the run record: a step's poses can be replayed offline
        dump = self.record.path(f"steps/estimate_step_{step_index}.json")
        dump.parent.mkdir(parents=True, exist_ok=True)
        dump.write_text(json.dumps({"request": req, "reply": rep}))
        return {c["id"]: (pose_from_json(c["T_cam_canon"]), pose_from_json(c["T_mesh_canon"]),
                          float(c.get("confidence", float("nan")))) for c in rep["components"]}

    def plan_transfer(self, arms: list[str], body: Body, targets: list[np.ndarray],
                      mating: list[str] = (), at: np.ndarray | None = None) -> tuple[str, np.ndarray]:
        """Plan pick then place (nothing moves) for each arm and each symmetric target; keep the first that works.
        With `at`, the part is imagined lying there: a feasibility check, nothing is kept."""
        if at is None:
            self.mating[body.id] = list(mating)
        self._set_scene(at=None if at is None else {body.id: at})
        errors: list[tuple[str, str]] = []
        for arm in arms:
            try:
                # a grasp with which this arm also reaches a place of the part
                toward = [pose_to_json(t) for t in targets[:16]]
                pick = self._json("/motion_planner/plan_pick", {"arm": arm, "part": body.id, "register": False,
                                                                "toward": toward}, timeout=60.0)
            except JsonServiceError as e:
                errors.append((e.code, f"{arm}: {e.code}: {e.message}"))
                continue
            q_lift = self._trajectory(pick, "lift")["points"][-1]["positions"]
            place_errors = []
            for k, target in enumerate(targets):
                req = {"arm": arm, "object_in_tool": pick["object_in_tool"], "target_pose": pose_to_json(target),
                       "q_start": q_lift, "register": False, "mating": list(mating)}
                try:
                    place = self._json("/motion_planner/plan_place", req, timeout=60.0)
                except JsonServiceError as e:
                    place_errors.append((e.code, e.message))
                    continue
                if at is not None:
                    return arm, target
                self._plans[body.id] = (arm, pick, place)
                self.record.event("transfer_planned", body=body.id, arm=arm, symmetric_variant=k,
                                  tried=len(place_errors) + 1)
                return arm, target
            codes = sorted({c for c, _ in place_errors})
            errors.append((place_errors[0][0], f"{arm}: place failed for all {len(targets)} symmetric targets "
                                               f"({', '.join(codes)}: {place_errors[0][1]})"))
        code = errors[0][0] if errors else "no_path"
        raise StepFailure(_PLAN_REASONS.get(code, "no_path"), f"{body.id}: " + "; ".join(m for _c, m in errors))

    def pick(self, arm: str, body: Body) -> None:
        cached = self._plans.get(body.id)
        if cached and cached[0] == arm:
            plan = cached[1]
        else:
            self._set_scene()
            try:
                plan = self._json("/motion_planner/plan_pick", {"arm": arm, "part": body.id}, timeout=60.0)
            except JsonServiceError as e:
                raise StepFailure(_PLAN_REASONS.get(e.code, "no_path"), f"pick {body.id} with {arm}: {e.message}") from e
        self._gripper(arm, False)
        self._execute(arm, self._trajectory(plan, "approach"), phase="approach")
        self._execute_joined(arm, self._trajectory(plan, "grasp"), "grasp")
        self._gripper(arm, True)
        self.held[arm] = body.id
        self.arm_of[body.id] = arm
        self._execute(arm, self._trajectory(plan, "lift"), phase="lift")
        self.node.object_in_tool[arm] = plan["object_in_tool"]
        self.seen_in_hand.pop(body.id, None)
        lay = self.poses.get(body.id)
        if not self.hardware:
            self.node.sim_part_poses(timeout=5.0)  # the gripper's sense of holding something (the sim's held_by)
            if self.node.held_by_arm.get(arm) is None:
                self.retreat.pop(arm, None)
                self.release(arm)  # open, out of the camera's way
                raise StepFailure("grasp_slipped", f"{arm} lifted nothing: {body.id} slipped out of the grasp")
        if self.node.look_in_hand and plan.get("held_pose"):
            slipped = self._look_in_hand(arm, body, plan["held_pose"], plan.get("grasp") or {})
            again = body.id in self.set_back
            self.set_back.discard(body.id)
            if slipped is not None and again and self._last_shift_mm <= 1e3 * self.node.in_hand_keep_shift:
                # off again after it was set back where it lay: it is firmly held where it is seen
                self.seen_in_hand[body.id] = slipped
                self.record.event("held_as_seen", body=body.id, arm=arm, shift_mm=round(self._last_shift_mm, 2))
                return
            if slipped is not None and lay is not None:
                self.set_back.add(body.id)
                self._set_back(arm, body, lay, slipped)
                raise StepFailure("grasp_slipped", f"{body.id} sits in {arm}'s hand far from where the pick put it; "
                                                   "set back down where it lay")

    def _set_back(self, arm: str, body: Body, T_lay: np.ndarray, seen: np.ndarray) -> None:
        """Put a part held askew back where it lay (planned with the grasp as seen), let go, back out."""
        req = {"arm": arm, "target_pose": pose_to_json(T_lay), "mating": [], "seen_pose": pose_to_json(seen)}
        obj = self.node.object_in_tool.get(arm)
        req.update({"object_in_tool": obj} if obj and obj["part"] == body.id else {"part": body.id})
        try:
            plan = self._json("/motion_planner/plan_place", req, timeout=60.0)
        except JsonServiceError:  # no way down found: dropped from the lift height (a few cm onto the table)
            self.retreat.pop(arm, None)
            self.release(arm)
            return
        self._execute(arm, self._trajectory(plan, "carry"), phase="carry")
        self._execute(arm, self._trajectory(plan, "insert"), phase="insert")
        self.retreat[arm] = self._trajectory(plan, "retreat")
        self.release(arm)

    def _look_in_hand(self, arm: str, body: Body, held_pose: dict[str, Any], grasp: dict[str, Any]
                      ) -> np.ndarray | None:
        """Where the lifted part sits in the hand, as the camera sees it; the place is then planned from that.
        Returns the seen pose when it is too far from the planned one to be held that way (else None)."""
        try:
            rep = self._json("/perception/locate", {"body": body.id, "prior": held_pose}, timeout=30.0)
        except JsonServiceError as e:
            self.record.event("in_hand_not_seen", body=body.id, arm=arm, reason=f"{e.code}: {e.message}")
            return
        fields = {k: rep[k] for k in ("shift_mm", "angle_deg", "n_points", "fitness") if k in rep}
        if not rep.get("found"):
            self.record.event("in_hand_not_seen", body=body.id, arm=arm, reason=rep.get("reason", ""), **fields)
            return
        shift_mm = float(rep.get("shift_mm", 0.0))
        if rep.get("shift_xyz_mm") and grasp.get("pose"):
            T_tool = pose_from_json(grasp["pose"])
            shift_mm = loosening_shift(np.asarray(rep["shift_xyz_mm"], float), T_tool, str(grasp.get("kind", "")))
            fields["loosening_mm"] = round(shift_mm, 2)
            # in the tool frame (x along a stick or a board's edge, y closing, z approach): which way it moved
            fields["shift_tool_mm"] = [round(float(v), 1) for v in T_tool[:3, :3].T @ np.asarray(rep["shift_xyz_mm"])]
        self._last_shift_mm = shift_mm
        if shift_mm > 1e3 * self.node.in_hand_max_shift:
            # 33 of 35 looks in session 8 moved the grasp 0.3-5 mm; after a 15 mm one a leg was pressed on 30 deg
            # askew, after a 28 mm one it fell: held like that it is set back down and taken again
            self.record.event("in_hand_slipped", body=body.id, arm=arm, **fields)
            return pose_from_json(rep["pose"])
        self.seen_in_hand[body.id] = pose_from_json(rep["pose"])
        self.record.event("seen_in_hand", body=body.id, arm=arm, **fields)
        return None

    def place(self, arm: str, body: Body, T_world_target: np.ndarray) -> None:
        self.node.publish_targets({body.id: T_world_target})
        cached = self._plans.pop(body.id, None)
        planned = cached[2] if cached and cached[0] == arm else None
        seen = self.seen_in_hand.pop(body.id, None)
        plan = planned if seen is None else None
        req = {"arm": arm, "target_pose": pose_to_json(T_world_target), "mating": self.mating.get(body.id, [])}
        # the grasp of this arm's pick, or (none kept, e.g. after a restart) the planner's own memory of it
        obj = self.node.object_in_tool.get(arm)
        req.update({"object_in_tool": obj} if obj and obj["part"] == body.id else {"part": body.id})
        if seen is not None:
            try:
                plan = self._json("/motion_planner/plan_place", {**req, "seen_pose": pose_to_json(seen)}, timeout=60.0)
            except JsonServiceError as e:
                # the grasp as seen may be a few mm from what was feasible (a straight insertion near a limit)
                self.record.event("seen_grasp_unplannable", body=body.id, arm=arm, reason=f"{e.code}: {e.message}")
                plan = planned
        if plan is None:
            try:
                plan = self._json("/motion_planner/plan_place", req, timeout=60.0)
            except JsonServiceError as e:
                raise StepFailure(_PLAN_REASONS.get(e.code, "no_path"), f"place {body.id} with {arm}: {e.message}") from e
        self.placed_grasp[arm] = plan.get("object_in_tool")
        self.inserted_at[arm] = (body.id, T_world_target.copy(), False)
        self._execute(arm, self._trajectory(plan, "carry"), phase="carry")
        plan = self._look_above_target(arm, body, req, plan)
        insert = self._trajectory(plan, "insert")
        if insert:
            # guarded (guarded_insertion): a part that meets its mate early (its grasp a few mm off) rests there for
            # the world's judgement instead of being pressed on
            res = self._insert(arm, body, insert)
            if not res.get("contact") and not res.get("blocked") and not self.hardware:
                touching = [t for t in self._touching(arm) if t["link"] == body.id]
                if touching:  # in to its goal, yet pressing on something (a part that turned in the hand)
                    self.record.event("insert_touching", body=body.id, arm=arm, touching=touching[:3])
            if res.get("contact"):
                self.record.event("insert_contact", body=body.id, arm=arm, message=res.get("message", ""),
                                  touching=self._touching(arm)[:3])
        self.retreat[arm] = self._trajectory(plan, "retreat")

    def _look_above_target(self, arm: str, body: Body, req: dict[str, Any], plan: dict[str, Any]) -> dict[str, Any]:
        """Above its target, before the insertion: where the held part sits in the hand now. Turned since the lift
        (it met something on the carry), the insertion is planned again from here with the grasp as seen; the
        plan to use is returned."""
        if not self.node.look_in_hand or not plan.get("pre_insert_pose"):
            return plan
        try:
            rep = self._json("/perception/locate", {"body": body.id, "prior": plan["pre_insert_pose"]}, timeout=30.0)
        except JsonServiceError as e:
            self.record.event("above_target_not_seen", body=body.id, arm=arm, reason=f"{e.code}: {e.message}")
            return plan
        fields = {k: rep[k] for k in ("shift_mm", "angle_deg", "n_points", "fitness") if k in rep}
        if not rep.get("found"):
            self.record.event("above_target_not_seen", body=body.id, arm=arm, reason=rep.get("reason", ""), **fields)
            return plan
        # above its mates the part's cloud mixes with theirs: in session 10 box slats seen there with 420-890 points
        # and fitness 0.84-0.97 read 2-12 deg "turned" and then went in at 0.3-2.3 deg as planned; only a look as
        # clear as one after the lift is acted on
        clear = int(rep.get("n_points", 0)) >= ABOVE_MIN_POINTS and float(rep.get("fitness", 0.0)) >= ABOVE_MIN_FITNESS
        turned = clear and float(rep.get("angle_deg", 0.0)) > self.node.above_target_max_turn
        self.record.event("seen_above_target", body=body.id, arm=arm, replanned=turned, **fields)
        if not turned:
            return plan
        try:
            again = self._json("/motion_planner/plan_place", {**req, "seen_pose": rep["pose"]}, timeout=60.0)
        except JsonServiceError as e:
            self.record.event("above_target_unplannable", body=body.id, arm=arm, reason=f"{e.code}: {e.message}")
            return plan
        self.placed_grasp[arm] = again.get("object_in_tool")
        self._execute(arm, self._trajectory(again, "carry"), phase="carry")
        return again

    def reinsert(self, arm: str, body: Body, T_world_target: np.ndarray) -> None:
        """A try of the insertion search: the held part, in contact with its mate, backed off, moved across and
        inserted again at T_world_target with the grasp of its place (planned from the arm's joints now)."""
        req = {"arm": arm, "target_pose": pose_to_json(T_world_target), "mating": self.mating.get(body.id, []),
               "backoff": float(self.node.insertion_backoff)}
        grasp = self.placed_grasp.get(arm)
        req.update({"object_in_tool": grasp} if grasp and grasp["part"] == body.id else {"part": body.id})
        seen = self._look_after_refusal(arm, body, req)
        for attempt in (0, 1):
            try:
                plan = self._json("/motion_planner/plan_place", {**req, **({"seen_pose": seen} if seen else {})},
                                  timeout=60.0)
                if seen:
                    self.placed_grasp[arm] = plan.get("object_in_tool")
                    seen = None  # the grasp as seen is now the place's grasp
            except JsonServiceError as e:
                raise StepFailure(_PLAN_REASONS.get(e.code, e.code), f"re-insert {body.id} with {arm}: {e.message}") \
                    from e
            try:
                self._execute(arm, self._trajectory(plan, "carry"), phase="carry")
                break
            except StepFailure as e:  # planned from a state the driver had already left: once more
                if attempt or "trajectory_discontinuity" not in e.message:
                    raise
                time.sleep(0.5)
        self._insert(arm, body, self._trajectory(plan, "insert"))
        self.retreat[arm] = self._trajectory(plan, "retreat")

    def _look_after_refusal(self, arm: str, body: Body, req: dict[str, Any]) -> dict[str, Any] | None:
        """Before the search's first try: a part turned in the fingers is refused at every offset. Backed off its
        mate (`refusal_look_backoff`) and looked at there, a clear look that finds it turned gives the grasp the
        search goes on with (as seen, JSON). `req` is the search's place request (its grasp and mates). (The stool's
        leg refused at 31 deg in session 11 was seen 0.4 deg from its planned grasp this way: that turn is not in
        the hand, and is not explained yet.)"""
        last = self.inserted_at.get(arm)
        if not self.node.look_in_hand or last is None or last[0] != body.id or last[2]:
            return None
        self.inserted_at[arm] = (last[0], last[1], True)  # once per place
        prior = pose_to_json(last[1])
        backoff = float(self.node.refusal_look_backoff)
        if backoff > 0:
            try:  # straight out along the insertion axis, contact with the mates allowed (as a search try's carry)
                out = self._json("/motion_planner/plan_place", {**req, "target_pose": pose_to_json(last[1]),
                                                                "backoff": backoff}, timeout=60.0)
                self._execute(arm, self._trajectory(out, "carry"), phase="carry")
                prior = out.get("pre_insert_pose", prior)
            except (JsonServiceError, StepFailure) as e:  # looked at where it is, as before
                self.record.event("refused_not_backed_off", body=body.id, arm=arm, reason=str(e)[:300])
        try:
            rep = self._json("/perception/locate", {"body": body.id, "prior": prior, "max_shift_m": 0.05},
                             timeout=30.0)
        except JsonServiceError as e:
            self.record.event("refused_not_seen", body=body.id, arm=arm, reason=f"{e.code}: {e.message}")
            return None
        fields = {k: rep[k] for k in ("shift_mm", "angle_deg", "n_points", "fitness") if k in rep}
        clear = rep.get("found") and int(rep.get("n_points", 0)) >= ABOVE_MIN_POINTS \
            and float(rep.get("fitness", 0.0)) >= ABOVE_MIN_FITNESS
        turned = bool(clear) and float(rep.get("angle_deg", 0.0)) > self.node.above_target_max_turn
        self.record.event("seen_after_refusal", body=body.id, arm=arm, found=bool(rep.get("found")),
                          regrasped_as_seen=turned, **fields)
        return rep["pose"] if turned else None

    def _insert(self, arm: str, body: Body, insert: dict[str, Any]) -> dict[str, Any]:
        """The insertion move. One that stops short of its goal, pressing on (the part met its mate or the base a
        few mm off), is no failure of the arm: the world judges where the part is, and the search may follow."""
        try:
            return self._execute(arm, insert, guarded=self.node.guarded_insertion, phase="insert")
        except StepFailure as e:
            if "goal_not_reached" not in e.message:
                raise
            self.record.event("insert_blocked", body=body.id, arm=arm, message=e.message)
            return {"blocked": True, "message": e.message}

    def _sim_id(self, body_id: str) -> str:
        """The simulator's name for a body: identical parts may be told apart differently by perception."""
        truth = self.node.sim_part_poses(timeout=5.0)
        return identity.simulator_id(body_id, self.poses.get(body_id), truth, self.equivalence,
                                     self.prepared.item.meshes)

    def hold_base(self, base: Body, movers: list[Body]) -> None:
        """Clamp the step's base to the table; release any mover that was clamped as an earlier base."""
        if self.hardware:
            return
        for m in movers:
            sim = self.clamped.pop(m.id, None)
            if sim:
                self._json("/sim/unfasten", {"part": sim, "to": "table"}, timeout=10.0)
        if base.id not in self.clamped:
            sim = self._sim_id(base.id)
            try:
                self._json("/sim/fasten", {"part": sim, "to": "table"}, timeout=10.0)
            except JsonServiceError as e:
                if "already" not in e.message:  # a resumed run finds its clamp still on
                    raise StepFailure("fasten_failed", f"cannot clamp {base.id}: {e.message}") from e
            self.clamped[base.id] = sim

    def fasten(self, body: Body, to: Body) -> dict[str, Any]:
        """The world judges the insertion: on hardware the operator confirms it; in simulation `/sim/fasten` (no
        target from here) fastens the held part at its design pose or refuses it off_target."""
        if self.hardware:
            self.node.wait_for_operator(f"insert {body.id} into {to.id} and confirm")
            return {"judge": "operator", "matches": True}
        self.node.sim_part_poses(timeout=5.0)  # a fresh message: which sim part the arm holds now
        arm = self.arm_of.get(body.id)
        part = self.node.held_by_arm.get(arm) if arm else None
        if part is None:
            raise StepFailure("part_dropped", f"{arm} is not holding {body.id}")
        other = self._sim_id(to.id)
        rep = self._fasten_judged(part, other)
        if not rep.get("design"):
            # fastened unjudged: a simulator restarted without the item's design. Undone, the design sent again,
            # and judged; a step is never done on a fastening the world did not judge
            self.record.event("design_resent", part=part, to=other)
            self._json("/sim/unfasten", {"part": part, "to": other}, timeout=10.0)
            self.node._set_design(self.prepared, self.record)
            rep = self._fasten_judged(part, other)
        self.fastened.append([part, other])
        self.sim_ids[body.id] = part
        design = rep.get("design") or {}
        # no design in the reply: the simulator was given none (fastened where it was; not a design match)
        out: dict[str, Any] = {"judge": "world", "matches": bool(design["ok"]) if design else None, "sim_part": part,
                               "sim_to": other, "position_error": design.get("position_error"),
                               "angle_error": design.get("angle_error"), "slot": design.get("slot")}
        meshes = self.prepared.item.meshes
        if len(body.parts) == 1:
            # the held sim part may be another of the identical parts: the same shape elsewhere in its mesh frame
            out["pose"] = identity.pose_as_part(pose_from_json(rep["pose"]), identity.part_of(part), body.parts[0],
                                                meshes)
        q = identity.part_of(to.id)
        if rep.get("to_pose") and q in to.offsets:
            # where the base's part was when the part went in (pressing may have moved it): the fastened relation
            out["base_part"] = q
            out["base_part_pose"] = identity.pose_as_part(pose_from_json(rep["to_pose"]), identity.part_of(other), q,
                                                          meshes)
        return out

    def _fasten_judged(self, part: str, other: str) -> dict[str, Any]:
        try:
            return self._json("/sim/fasten", {"part": part, "to": other}, timeout=10.0)
        except JsonServiceError as e:
            if e.code == "off_target":
                raise StepFailure("off_target", e.message, details={
                    "judge": "world", "sim_part": part, "sim_to": other, **off_target_details(e.message)}) from e
            raise StepFailure("fasten_failed", e.message) from e

    def release(self, arm: str) -> None:
        self._gripper(arm, False)
        self.held.pop(arm, None)
        retreat = self.retreat.pop(arm, None)
        if retreat:
            self._execute(arm, retreat, phase="retreat")
        self.clear_view([arm])

    def go_home(self, arm: str) -> None:
        """Out of the other arm's way (after setting a part down for it); with perception it is turned away
        already, clear of the camera."""
        if self.job.perception != "oracle":
            return
        self._go(arm, self.node.cell.arms[arm].home)

    def recover_arms(self, arms: list[str]) -> None:
        """Start of a run (fresh or resumed after a crash): open the grippers and bring the arms home."""
        for arm in arms:
            try:
                self._gripper(arm, False)
                cfg = self.node.cell.arms[arm]
                home = cfg.clear if self.job.perception != "oracle" and cfg.clear is not None else cfg.home
                self._go(arm, home)
            except (JsonServiceError, StepFailure) as e:
                self.record.event("recover_arm_failed", arm=arm, reason=str(e))

    def clear_view(self, arms: list[str]) -> None:
        """Turn arms away from the table so the camera sees every part (perception only)."""
        if self.job.perception == "oracle":
            return
        for arm in arms:
            q_clear = self.node.cell.arms[arm].clear
            if q_clear is None:
                continue
            try:
                self._go(arm, q_clear)
            except JsonServiceError as e:
                if "already" in e.message or e.code == "trivial":
                    continue
                raise StepFailure(_PLAN_REASONS.get(e.code, "no_path"), f"{arm} cannot clear the view: {e.message}") from e

    def snapshot(self, path: Path) -> None:
        if not self.hardware:
            self._json("/sim/snapshot", {"path": str(path)}, timeout=20.0)


class AssemblyExecutive(M2SNode):
    def __init__(self) -> None:
        super().__init__("assembly_executive")
        p = self.declare_params(PARAMS)
        self.hardware = p["cell_backend"] != "sim"
        self._apply(p)
        self._restore_parameters()  # a `job` set at run time survives a restart of this node
        self._busy = threading.Lock()
        self._cancel = threading.Event()
        self._confirm = threading.Event()
        self._current = "idle"
        self._json_clients: dict[str, Any] = {}
        self._truth: dict[str, np.ndarray] = {}
        self._truth_event = threading.Event()
        self._labeled: Image | None = None
        self.object_in_tool: dict[str, Any] = {}
        self.held_by_arm: dict[str, str] = {}
        self._port: RosCellPort | None = None

        self.pub_status = self.json_publisher("/assembly/status", "progress", latched=True)
        self.pub_targets = self.create_publisher(PoseArray, "/assembly/target_poses", QOS_LATCHED)
        self.create_service(Trigger, "/assemble", self.on_assemble, callback_group=self.cb_group)
        self.create_service(Trigger, "/assembly/cancel", self.on_cancel, callback_group=self.cb_group)
        self.create_service(Trigger, "/assembly/confirm", self.on_confirm, callback_group=self.cb_group)
        self.json_subscription("/sim/part_poses", "sim_part_poses", self._on_truth)
        self.create_subscription(Image, "/scene/labeled_image", self._on_labeled, QOS_LATCHED,
                                 callback_group=self.cb_group)
        self._cell_health: dict[str, Any] | None = None  # the orchestrator's health.json (None: not supervised)
        self._last_status: dict[str, Any] | None = None
        self.create_timer(2.0, self._watch_cell_health, callback_group=self.cb_group)
        self.status("idle", "waiting for /assemble")

    # -- plumbing -----------------------------------------------------------------------------------------------------
    def json_client_cached(self, name: str) -> Any:
        if name not in self._json_clients:
            self._json_clients[name] = self.json_client(name)
        return self._json_clients[name]

    def _on_truth(self, msg: dict[str, Any]) -> None:
        self._truth = {p["id"]: pose_from_json(p["pose"]) for p in msg.get("parts", [])}
        self.held_by_arm = {p["held_by"]: p["id"] for p in msg.get("parts", []) if p.get("held_by")}
        self._truth_event.set()

    def _on_labeled(self, msg: Image) -> None:
        self._labeled = msg

    def sim_part_poses(self, timeout: float = 5.0) -> dict[str, np.ndarray]:
        self._truth_event.clear()
        self._truth_event.wait(timeout)
        return dict(self._truth)

    def status(self, phase: str, message: str, step: int | None = None, total: int | None = None) -> None:
        payload: dict[str, Any] = {"phase": phase, "message": message, "stamp": time.time()}
        if step is not None:
            payload["step"] = int(step)
        if total is not None:
            payload["steps_total"] = int(total)
        self._current = f"{phase}: {message}"
        self._last_status = payload
        self._publish_status(payload)
        self.get_logger().info(f"[{phase}] {message}")

    def _publish_status(self, payload: dict[str, Any]) -> None:
        h = self._cell_health
        if h is not None:  # a node the orchestrator gave up on makes the whole cell unhealthy
            payload = {**payload, "cell": {"healthy": bool(h.get("healthy", True)), "gave_up": list(h.get("gave_up", []))}}
        self.pub_status.publish(payload)

    def _watch_cell_health(self) -> None:
        d = os.environ.get("M2S_CELL_RUN_DIR")
        if not d:
            return
        try:
            h = json.loads((Path(d) / "health.json").read_text())
        except (OSError, ValueError):
            return
        changed = self._cell_health is None or h.get("healthy") != self._cell_health.get("healthy") or \
            h.get("gave_up") != self._cell_health.get("gave_up")
        self._cell_health = h
        if changed and self._last_status is not None:
            if not h.get("healthy", True):
                self.get_logger().error(f"cell unhealthy: the orchestrator gave up on {h.get('gave_up')}")
            self._publish_status(dict(self._last_status))

    def death_watch(self, node: str) -> Any:
        """A check for a wait on `node`: what the orchestrator's health.json says happened to it since now (died,
        or restarted under a new pid), or None; never fires in a cell without an orchestrator."""
        d = os.environ.get("M2S_CELL_RUN_DIR")

        def read() -> dict[str, Any] | None:
            try:
                return json.loads((Path(d) / "health.json").read_text())["nodes"][node]
            except (OSError, ValueError, KeyError, TypeError):
                return None

        first = read() if d else None
        if first is None:
            return lambda: None

        def lost() -> str | None:
            now = read()
            if now is None:
                return None
            if not now.get("alive", True):
                return f"{node} died (pid {first.get('pid')})"
            if now.get("pid") != first.get("pid"):
                return f"{node} restarted (pid {first.get('pid')} -> {now.get('pid')})"
            return None

        return lost

    def publish_targets(self, targets: dict[str, np.ndarray]) -> None:
        self.pub_targets.publish(pose_array("world", list(targets.values()), self.get_clock().now().to_msg()))

    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    def wait_for_operator(self, what: str, timeout: float = 600.0) -> None:
        self._confirm.clear()
        self.status("confirm", f"operator: {what}, then call /assembly/confirm")
        if not self._confirm.wait(timeout):
            raise StepFailure("no_confirmation", f"no operator confirmation for '{what}' within {timeout:.0f} s")

    # -- services -----------------------------------------------------------------------------------------------------
    def on_cancel(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        running = self._busy.locked()
        self._cancel.set()
        if running:
            for arm in ("left_arm", "right_arm"):
                try:
                    self.call_service(Trigger, f"/{arm}/stop", Trigger.Request(), timeout=2.0)
                except JsonServiceError:
                    pass
        res.success = running
        res.message = "cancelling: arms stopped, the run ends after the current phase" if running else "nothing is running"
        return res

    def on_confirm(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        self._confirm.set()
        res.success, res.message = True, "confirmed"
        return res

    def on_assemble(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        if not self._busy.acquire(blocking=False):
            res.success = False
            res.message = f"refused: an assembly is already running ({self._current})"
            return res
        try:
            self._cancel.clear()
            summary = self.assemble()
            res.success = summary["steps_done"] == summary["steps_total"]
            res.message = json.dumps(summary)
        except Exception as e:  # noqa: BLE001 - report the reason, keep the node
            self.get_logger().error(f"/assemble failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
            self.status("failed", f"{type(e).__name__}: {e}")
            res.success = False
            res.message = json.dumps({"steps_done": 0, "steps_total": 0, "error": f"{type(e).__name__}: {e}"})
        finally:
            self._busy.release()
        return res

    # -- parameters and crash-only state -------------------------------------------------------------------------------
    def _apply(self, values: dict[str, Any]) -> None:
        if "job" in values:
            self.job_ref = str(values["job"])
        if "run_root" in values:
            self.run_root = Path(str(values["run_root"]) or (REPO_ROOT / "runs" / "jobs"))
        if "guarded_insertion" in values:
            self.guarded_insertion = bool(values["guarded_insertion"])
        if "look_in_hand" in values:
            self.look_in_hand = bool(values["look_in_hand"])
        if "resume_failed" in values:
            self.resume_failed = bool(values["resume_failed"])
        for name in ("estimate_timeout", "insertion_search_step", "insertion_search_rings", "insertion_search_layers",
                     "insertion_backoff", "in_hand_max_shift", "above_target_max_turn", "refusal_look_backoff",
                     "in_hand_keep_shift"):
            if name in values:
                setattr(self, name, values[name])

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        # a run under way keeps its job and run folder: both are read again by the next /assemble
        self._apply(changes)
        self._save_parameters({k: v for k, v in changes.items() if k in PERSISTED})

    def _state_file(self) -> Path | None:
        """Where this node keeps its run-time parameters: the cell's run folder (M2S_CELL_RUN_DIR, set by the
        orchestrator), so a restart within one bring-up gets them back and a new bring-up starts from the config."""
        d = os.environ.get("M2S_CELL_RUN_DIR")
        return Path(d) / f"{self.get_name()}.params.json" if d else None

    def _save_parameters(self, changed: dict[str, Any]) -> None:
        f = self._state_file()
        if not changed or f is None:
            return
        try:
            old = json.loads(f.read_text()) if f.exists() else {}
            tmp = f.with_suffix(".tmp")
            tmp.write_text(json.dumps({**old, **changed}))
            tmp.replace(f)  # atomic: a crash never leaves half a file
        except (OSError, ValueError) as e:
            self.get_logger().warning(f"cannot save parameters to {f}: {e}")

    def _restore_parameters(self) -> None:
        from rclpy.parameter import Parameter

        f = self._state_file()
        if f is None or not f.exists():
            return
        try:
            saved = json.loads(f.read_text())
            params = [Parameter(k, value=str(v)) for k, v in saved.items() if k in PERSISTED]
            if params:  # through the parameter checks; on_parameters_changed applies them
                for r in self.set_parameters(params):
                    if not r.successful:
                        self.get_logger().warning(f"a saved parameter was refused: {r.reason}")
                self.get_logger().info(f"restored run-time parameters {saved} from {f}")
        except (OSError, ValueError) as e:
            self.get_logger().warning(f"cannot restore parameters from {f}: {e}")

    # -- the job ---------------------------------------------------------------------------------------------------------
    def _record_for(self, job: Job) -> tuple[RunRecord, bool]:
        """The run of this job to go on with (resume), or a new run folder. Resumed: a run a crash cut short, and
        (resume_failed) one that ended failed in this bring-up of the cell, for the same job: after a fault the next
        /assemble works from the world as it is and keeps what was fastened. A finished run is never resumed."""
        root = self.run_root / job.name
        current = root / "current.txt"
        key, cell = job.key(), os.environ.get("M2S_CELL_RUN_DIR", "")
        if current.exists():
            rec = RunRecord(Path(current.read_text().strip()))
            state = rec.load_state()
            if state and not state.get("complete"):
                if not state.get("ended"):
                    return rec, True
                if getattr(self, "resume_failed", True) and cell and state.get("cell") == cell \
                        and state.get("job_key") == key:
                    return rec, True
        stamp = time.strftime("%Y%m%d-%H%M%S")
        folder = root / stamp
        for n in range(2, 1000):  # two runs in one second get two folders
            if not folder.exists():
                break
            folder = root / f"{stamp}-{n}"
        rec = RunRecord(folder)
        root.mkdir(parents=True, exist_ok=True)
        # saved before the first motion: a crash from here on (mid-step 1 included) resumes this run
        rec.save_state({"done_steps": [], "complete": False, "ended": False, "job": job.name, "job_key": key,
                        "cell": cell})
        current.write_text(str(rec.root))
        return rec, False

    def assemble(self) -> dict[str, Any]:
        t0 = time.monotonic()
        job = Job.load(self.job_ref)  # re-read: `m2s param set` may change the job
        prepared = prepare_job(job, self.cell)
        for part in range(len(prepared.item.meshes)):  # decomposed once per item, before any plan needs them
            prepared.collision_path(part)
        record, resumed = self._record_for(job)
        record.event("assemble", job=job.name, resumed=resumed, source=job.source)
        port = RosCellPort(self, prepared, record)
        self._port = port
        if not port.hardware:
            self._set_design(prepared, record)  # before any part is fastened: the world judges every insertion
            self._sync_sim(prepared, record, resumed)
        if resumed and record.path("world.json").exists():
            port.fastened = json.loads(record.path("world.json").read_text()).get("fastened", [])
        port.recover_arms(list(job.arms))
        if job.perception != "oracle":
            port.clear_view(list(job.arms))
            self.status("perceive", "capturing the table")
            # a run resumed before its first step was done (a crash mid-step 1) starts from a fresh look too
            fresh = not resumed or not record.load_state().get("done_steps")
            port.locate([Body(f"p{i}", [i], {i: np.eye(4)}) for i in range(prepared.item.parts_ct)]
                        if fresh else [])
            time.sleep(0.5)  # the labelled image is published right after the detection
            self._save_scene_image(record)
        graph = self._graph(prepared, record, resumed)
        port.equivalence = [list(g) for g in graph.get("equivalence", [])]
        images = step_images_for_graph(graph, prepared.item, prepared.manual_dir, seed=job.layout_seed)
        meshes = {i: m for i, m in enumerate(prepared.item.meshes)}
        runner = AssemblyRunner(
            port=port, record=record, meshes=meshes, graph=graph, manual_images=images, arms=list(job.arms),
            pose_source=job.pose_source, position_tolerance=job.position_tolerance,
            angle_tolerance=job.angle_tolerance, seed=job.layout_seed,
            progress=lambda k, n, phase, msg: self._progress(prepared, record, k, n, phase, msg), cancel=self._cancel,
            table_size=self.cell.table_size, min_pose_confidence=job.min_pose_confidence,
            search_step=0.0 if port.hardware else float(self.insertion_search_step),
            search_rings=int(self.insertion_search_rings), search_layers=int(self.insertion_search_layers),
            arm_bases={a: self.cell.arms[a].base[:3, 3] for a in job.arms if a in self.cell.arms},
            reach=reachable_region(self.cell)[2])
        summary = runner.run()
        self._save_world(prepared, record)
        seconds = round(time.monotonic() - t0, 1)
        capture = None if port.hardware else {"position_mm": round(1e3 * job.capture_position, 2),
                                              "angle_deg": round(float(np.degrees(job.capture_angle)), 2)}
        judge = "the operator (hardware)" if port.hardware else (
            f"the simulator against the item's design (capture range {capture['position_mm']:g} mm / "
            f"{capture['angle_deg']:g} deg)")
        provenance = graph.get("provenance", {})
        report = record.write_report(
            f"Assembly of {prepared.item.name} ({job.name})",
            {"steps done": f"{summary['steps_done']} / {summary['steps_total']}", "seconds": seconds,
             "graph from": f"{provenance.get('backend')} ({'oracle: the manual annotations' if provenance.get('oracle') else provenance.get('model')})",
             "poses from": job.pose_source, "perception": job.perception, "resumed": resumed,
             "matches design": summary["matches_design"], "insertion judged by": judge,
             "failure": (summary.get("failed") or {}).get("reason", "none")},
            runner.results, {"Labelled scene": "scene_labeled.png", "Assembly graph": "graph.png"})
        record.event("report", path=str(report))
        return {"steps_done": summary["steps_done"], "steps_total": summary["steps_total"], "seconds": seconds,
                "report": str(report), "run_dir": str(record.root), "resumed": resumed,
                "failed": (summary.get("failed") or {}).get("reason"),
                "matches_design": summary["matches_design"], "capture": capture, "design": summary["design"]}

    def _progress(self, prepared: PreparedJob, record: RunRecord, k: int, n: int, phase: str, msg: str) -> None:
        self.status(phase, msg, k, n)
        if phase == "verified":  # a fastened step: what a restarted simulator must get back
            self._save_world(prepared, record)

    def _save_scene_image(self, record: RunRecord) -> None:
        msg = self._labeled
        if msg is None or record.path("scene_labeled.png").exists():
            return
        import cv2

        try:  # the one decoder: honours the row step and the encoding
            rgb = imaging.to_rgb(msg.encoding, imaging.decode(msg.encoding, msg.height, msg.width, msg.step,
                                                              bytes(msg.data), bool(msg.is_bigendian)))
        except imaging.ImageFormatError as e:
            self.get_logger().warning(f"scene image not saved: {e}")
            return
        cv2.imwrite(str(record.path("scene_labeled.png")), np.ascontiguousarray(rgb[:, :, ::-1]))

    def _graph(self, prepared: PreparedJob, record: RunRecord, resumed: bool) -> dict[str, Any]:
        path = record.path("graph.json")
        if resumed and path.exists():
            return json.loads(path.read_text())
        self.status("plan", f"assembly graph from {prepared.job.planner}")
        # the job's planner and its `vlm:` settings (an OpenAI-compatible VLM, when configured)
        req: dict[str, Any] = {"item": str(prepared.item_dir), **prepared.job.plan_request()}
        scene = record.path("scene_labeled.png")
        if scene.exists():
            req["scene_image"] = str(scene)
        graph = self.json_client_cached("/manual_planner/plan").call(req, timeout=300.0)
        path.write_text(json.dumps(graph, indent=1))
        try:
            from m2s_ros.core.graph.graph_png import draw_graph_png

            draw_graph_png(graph, record.path("graph.png"))
        except Exception as e:  # noqa: BLE001 - the picture is a nicety
            self.get_logger().warning(f"graph picture failed: {e}")
        return graph

    def _set_design(self, prepared: PreparedJob, record: RunRecord) -> None:
        """The item's design to the simulator: parts in assembled pose (identity: the IKEA-Manual layout keeps every
        mesh in assembled pose), classes of identical parts, connections, and the job's capture range."""
        from m2s_ros.core.sim.design import mesh_shape_symmetries

        item, job = prepared.item, prepared.job
        # found here (cached per shape in this process; the runner asks for the same) rather than beside physics
        req = {"parts": [{"id": f"p{i}", "mesh": str(prepared.mesh_path(i)),
                          "symmetries": [pose_to_json(S) for S in mesh_shape_symmetries(item.meshes[i])]}
                         for i in range(item.parts_ct)],
               "equivalence": [[f"p{i}" for i in g] for g in item.equivalence_groups() if len(g) > 1],
               "connections": [[f"p{a}", f"p{b}"] for a, b in item.connections],
               "capture": {"position": job.capture_position, "angle": job.capture_angle}}
        rep = self.json_client_cached("/sim/set_design").call(req, timeout=120.0)
        record.event("design_set", parts=rep.get("parts"), capture=rep.get("capture"),
                     symmetries=rep.get("symmetries"))

    def _sync_sim(self, prepared: PreparedJob, record: RunRecord, resumed: bool) -> None:
        """Fresh run: the layout on an empty table. Resumed run: a restarted simulator gets the recorded world back."""
        truth = self.sim_part_poses(timeout=3.0)
        world_file = record.path("world.json")
        if resumed and world_file.exists():
            world = json.loads(world_file.read_text())
            if set(truth) >= set(world["poses"]):
                return
            self.status("resume", "simulator lost its parts: restoring the recorded world")
            poses = {k: pose_from_json(v) for k, v in world["poses"].items()}
            fasten = world.get("fastened", [])
        else:
            poses, fasten = prepared.layout, []
        self.call_service(Trigger, "/sim/clear", Trigger.Request(), timeout=10.0)
        parts = [{"id": pid, "mesh": str(prepared.mesh_path(int(pid[1:]))), "pose": pose_to_json(T)}
                 for pid, T in poses.items()]
        self.json_client_cached("/sim/spawn").call({"parts": parts}, timeout=120.0)
        for a, b in fasten:
            self.json_client_cached("/sim/fasten").call({"part": a, "to": b}, timeout=10.0)
        record.event("world_spawned", parts=len(parts), fastened=len(fasten))

    def _save_world(self, prepared: PreparedJob, record: RunRecord) -> None:
        if self.hardware:
            return
        truth = self.sim_part_poses(timeout=3.0)
        fastened = self._port.fastened if self._port else []
        record.path("world.json").write_text(json.dumps(
            {"poses": {k: pose_to_json(v) for k, v in truth.items()}, "fastened": fastened}, indent=1))


def main(args: list[str] | None = None) -> int:
    return run_node(AssemblyExecutive, args, num_threads=8)


if __name__ == "__main__":
    raise SystemExit(main())
