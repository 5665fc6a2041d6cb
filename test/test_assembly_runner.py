"""The assembly runner on an in-process fake cell: alignment math, failures with reasons, resume without redoing."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from m2s_ros.core.assembly.alignment import ComponentEstimate, pose_error, world_targets
from m2s_ros.core.assembly.run_record import RunRecord
from m2s_ros.core.assembly.runner import AssemblyRunner, StepFailure
from m2s_ros.core.geometry import canonicalize, invert, make_pose, transform_points


def _stool() -> dict[int, trimesh.Trimesh]:
    """Seat (part 0) on top and three legs below it, in the assembled frame."""
    seat = trimesh.creation.box((0.4, 0.4, 0.03))
    seat.apply_translation((0, 0, 0.45))
    meshes = {0: seat}
    for i, (x, y) in enumerate([(0.15, 0.15), (-0.15, 0.15), (0.0, -0.15)], start=1):
        leg = trimesh.creation.box((0.04, 0.04, 0.43))
        leg.apply_translation((x, y, 0.215))
        meshes[i] = leg
    return meshes


GRAPH = {"steps": [{"id": 0, "children": [[0], [1]]}, {"id": 1, "children": [[0, 1], [2]]},
                   {"id": 2, "children": [[0, 1, 2], [3]]}], "equivalence": [[1, 2, 3]]}


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(rng.uniform(-0.3, 0.3, 3) + [0, 0, 0.5], Rotation.random(random_state=rng).as_quat())


class FakeCell:
    """Teleports bodies; the 'estimator' is exact (ground truth seen from a random manual camera)."""

    def __init__(self, meshes, seed=0, fail_pick_on=None, estimate_noise=0.0):
        self.rng = np.random.default_rng(seed)
        self.meshes = meshes
        self.world = {f"p{p}": _random_pose(self.rng) for p in meshes}  # T_world_body of every body
        self.T_cam_item = _random_pose(self.rng)
        self.fail_pick_on = fail_pick_on
        self.noise = estimate_noise
        self.calls: list[str] = []

    def locate(self, bodies):
        return {b.id: self.world[b.id] for b in bodies if b.id in self.world}

    def estimate(self, step_index, image, clouds, equivalence, bodies=None):
        out = {}
        for cid, cloud in clouds.items():
            _, T_body_canon = canonicalize(cloud)
            # assembled: body frame of component = first member's mesh frame = item frame (offsets identity here)
            body_parts = [int(cid[1:])]
            T_cam_body = self.T_cam_item
            T = T_cam_body @ T_body_canon
            if self.noise:
                T = T.copy()
                T[:3, 3] += self.noise
            out[cid] = (T, T_body_canon)
        return out

    def pick(self, arm, body):
        self.calls.append(f"pick {arm} {body.id}")
        if body.id == self.fail_pick_on:
            raise StepFailure("no_ik", f"no IK for a grasp of {body.id}")

    def place(self, arm, body, T):
        self.calls.append(f"place {arm} {body.id}")
        self.world[body.id] = T.copy()

    def fasten(self, body, to):
        self.calls.append(f"fasten {body.id} {to.id}")
        del self.world[body.id]

    def release(self, arm):
        self.calls.append(f"release {arm}")

    def snapshot(self, path):
        Path(path).write_bytes(b"")


def _runner(tmp_path, cell, **kw):
    images = {s["id"]: tmp_path / f"m{s['id']}.png" for s in GRAPH["steps"]}
    for p in images.values():
        p.write_bytes(b"png")
    return AssemblyRunner(port=cell, record=RunRecord(tmp_path / "run"), meshes=_stool(), graph=GRAPH,
                          manual_images=images, arms=["left_arm", "right_arm"], points_per_component=512, **kw)


def test_alignment_recovers_world_targets_from_exact_estimates():
    rng = np.random.default_rng(1)
    T_world_cam = _random_pose(rng)
    comps = []
    truth = {}
    for cid in ("a", "b", "c"):
        T_world_body_target = _random_pose(rng)
        T_body_canon = _random_pose(rng)
        current = T_world_body_target if cid == "a" else _random_pose(rng)
        truth[cid] = T_world_body_target
        comps.append(ComponentEstimate(cid, current, T_body_canon, invert(T_world_cam) @ T_world_body_target @ T_body_canon))
    targets = world_targets(comps, "a")
    for cid in "bc":
        dp, da = pose_error(targets[cid], truth[cid])
        assert dp < 1e-9 and da < 1e-6


def test_alignment_refuses_nan():
    c = ComponentEstimate("a", np.eye(4), np.eye(4), np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        world_targets([c], "a")


def test_runner_assembles_with_exact_estimates_and_records(tmp_path):
    cell = FakeCell(_stool())
    r = _runner(tmp_path, cell)
    summary = r.run()
    assert summary["steps_done"] == 3 and summary["failed"] is None
    # every leg was placed where the assembled item puts it relative to the seat
    body = r.bodies["p0"]
    assert body.parts == [0, 1, 2, 3]
    for p in (1, 2, 3):
        assert np.allclose(body.offsets[p], np.eye(4), atol=1e-6)
    assert (tmp_path / "run" / "state.json").exists()
    kinds = [e["event"] for e in RunRecord(tmp_path / "run").events()]
    assert kinds[0] == "run_start" and kinds[-1] == "run_end" and kinds.count("step_end") == 3


def test_ground_truth_pose_source_needs_no_estimator(tmp_path):
    cell = FakeCell(_stool())
    cell.estimate = None  # must not be called
    summary = _runner(tmp_path, cell, pose_source="ground_truth").run()
    assert summary["steps_done"] == 3


def test_failure_ends_the_step_with_its_reason_and_resume_does_not_redo(tmp_path):
    cell = FakeCell(_stool(), fail_pick_on="p2")
    summary = _runner(tmp_path, cell).run()
    assert summary["steps_done"] == 1
    assert summary["failed"]["reason"].startswith("no_ik")
    # a new runner (a restarted executive) on the same record resumes at step 2, never re-picking p1
    cell.fail_pick_on = None
    cell.calls.clear()
    summary = _runner(tmp_path, cell).run()
    assert summary["steps_done"] == 3
    assert not any("p1" in c for c in cell.calls if c.startswith("pick"))


def test_off_target_placement_is_not_fastened(tmp_path):
    cell = FakeCell(_stool())
    original_place = cell.place

    def sloppy_place(arm, body, T):
        T = T.copy()
        T[2, 3] += 0.1  # 10 cm off
        original_place(arm, body, T)

    cell.place = sloppy_place
    summary = _runner(tmp_path, cell).run()
    assert summary["steps_done"] == 0 and summary["failed"]["reason"].startswith("off_target")
    assert not any(c.startswith("fasten") for c in cell.calls)


def test_low_confidence_poses_fail_the_step_before_anything_moves(tmp_path):
    cell = FakeCell(_stool())
    exact = cell.estimate
    cell.estimate = lambda *a, **kw: {cid: (*e, 0.2) for cid, e in exact(*a, **kw).items()}
    summary = _runner(tmp_path, cell, min_pose_confidence=0.5).run()
    assert summary["steps_done"] == 0 and summary["failed"]["reason"].startswith("low_confidence")
    assert not any(c.startswith(("pick", "place", "fasten")) for c in cell.calls)
    # confident poses go through
    cell.estimate = lambda *a, **kw: {cid: (*e, 0.9) for cid, e in exact(*a, **kw).items()}
    (tmp_path / "again").mkdir()
    assert _runner(tmp_path / "again", cell, min_pose_confidence=0.5).run()["steps_done"] == 3


def test_target_inside_the_table_is_refused(tmp_path):
    cell = FakeCell(_stool())
    cell.T_cam_item = cell.T_cam_item.copy()
    # seat placed low: legs' targets below it would go through the table
    cell.world["p0"] = make_pose((0, 0, -0.3))
    summary = _runner(tmp_path, cell).run()
    assert summary["failed"]["reason"].startswith("estimate_too_far")


def test_cancel_stops_before_the_next_phase(tmp_path):
    cell = FakeCell(_stool())
    cancel = threading.Event()
    cancel.set()
    summary = _runner(tmp_path, cell, cancel=cancel).run()
    assert summary["steps_done"] == 0 and summary["failed"]["status"] == "cancelled"
    assert not cell.calls


def test_identical_parts_take_the_slot_on_their_own_side(tmp_path):
    """Two identical legs joined in one step, each lying on the side of the other's slot: they trade slots (the same
    item results) instead of crossing the table."""
    meshes = _stool()
    graph = {"steps": [{"id": 0, "children": [[0], [1], [2]]}], "equivalence": [[1, 2, 3]]}
    cell = FakeCell(meshes)
    cell.world["p0"] = np.eye(4)  # the seat where the item frame puts it
    # leg 1's slot is at x = +0.15, leg 2's at x = -0.15; put each on the other side of the table
    cell.world["p1"] = make_pose((-0.5 - 0.15, -0.15, 0.0))
    cell.world["p2"] = make_pose((0.5 + 0.15, -0.15, 0.0))
    for pose_source in ("ground_truth", "model"):
        cell.calls.clear()
        world = {k: v.copy() for k, v in cell.world.items()}
        images = {0: tmp_path / "m0.png"}
        images[0].write_bytes(b"png")
        r = AssemblyRunner(port=cell, record=RunRecord(tmp_path / f"run_{pose_source}"), meshes=meshes, graph=graph,
                           manual_images=images, arms=["left_arm", "right_arm"], points_per_component=512,
                           pose_source=pose_source)
        placed = {}
        original = cell.place

        def place(arm, body, T, original=original):
            placed[body.id] = transform_points(T, meshes[int(body.id[1:])].centroid[None])[0]
            original(arm, body, T)

        cell.place = place
        summary = r.run()
        cell.place = original
        assert summary["steps_done"] == 1, summary
        # same item: two distinct seat corners are filled (ground truth may take a symmetric variant of the square
        # seat, which turns the slots about its centre); each leg travelled to the slot on its own side
        got = np.round([placed["p1"][:2], placed["p2"][:2]], 3)
        assert np.allclose(np.abs(got), 0.15, atol=2e-3) and not np.allclose(got[0], got[1]), pose_source
        here = np.array([transform_points(world[f"p{k}"], meshes[k].centroid[None])[0][:2] for k in (1, 2)])
        travel = np.linalg.norm(here - got, axis=1).sum()
        swapped = np.linalg.norm(here - got[::-1], axis=1).sum()
        assert travel <= swapped + 1e-9, pose_source
        if pose_source == "model":
            slots = sorted(np.round([meshes[1].centroid[:2], meshes[2].centroid[:2]], 3).tolist())
            assert sorted(got.tolist()) == slots
            assert placed["p1"][0] < 0 < placed["p2"][0]
        cell.world = world


def test_crash_inside_a_step_resumes_with_the_parts_already_fastened(tmp_path):
    """A crash after the first of a step's two legs was fastened: the restarted runner finds that leg inside the
    seat's body and places only the other one."""
    graph = {"steps": [{"id": 0, "children": [[0], [1], [2]]}, {"id": 1, "children": [[0, 1, 2], [3]]}],
             "equivalence": [[1, 2, 3]]}
    images = {s["id"]: tmp_path / f"m{s['id']}.png" for s in graph["steps"]}
    for p in images.values():
        p.write_bytes(b"png")

    def runner(cell):
        return AssemblyRunner(port=cell, record=RunRecord(tmp_path / "run"), meshes=_stool(), graph=graph,
                              manual_images=images, arms=["left_arm", "right_arm"], points_per_component=512,
                              pose_source="ground_truth")

    cell = FakeCell(_stool())
    original_pick, picks = cell.pick, []

    def crashing_pick(arm, body):
        picks.append(body.id)
        if len(picks) == 2:
            raise RuntimeError("the executive died")
        original_pick(arm, body)

    cell.pick = crashing_pick
    with pytest.raises(RuntimeError):
        runner(cell).run()
    first = picks[0]
    state = RunRecord(tmp_path / "run").load_state()
    assert not state["ended"] and sorted(next(b for b in state["bodies"] if b["id"] == "p0")["parts"]) == sorted([0, int(first[1:])])
    cell.pick = original_pick
    cell.calls.clear()
    summary = runner(cell).run()
    assert summary["steps_done"] == 2 and summary["failed"] is None
    assert first not in {c.split()[-1] for c in cell.calls if c.startswith("pick")}
    assert RunRecord(tmp_path / "run").load_state()["ended"]


class ReachCell(FakeCell):
    """Plans like the cell's port: the left arm reaches x < 0.1 m, the right arm x > -0.1 m (part centroids)."""

    REACH = {"left_arm": lambda x: x < 0.1, "right_arm": lambda x: x > -0.1}
    reason = "no_path"

    def plan_transfer(self, arms, body, targets, mating=(), at=None):
        part = int(body.id[1:])
        here = transform_points(self.world[body.id] if at is None else at, self.meshes[part].centroid[None])[0]
        for arm in arms:
            for T in targets:
                there = transform_points(T, self.meshes[part].centroid[None])[0]
                if self.REACH[arm](here[0]) and self.REACH[arm](there[0]):
                    self.calls.append(f"plan {arm} {body.id}" + (" what-if" if at is not None else ""))
                    return arm, T
        raise StepFailure(self.reason, f"{body.id}: no arm reaches both where it lies and its target")

    def go_home(self, arm):
        self.calls.append(f"home {arm}")


@pytest.mark.parametrize("reason", ["no_path", "no_ik"])
def test_a_part_one_arm_reaches_is_handed_to_the_arm_that_reaches_its_slot(tmp_path, reason):
    meshes = _stool()
    graph = {"steps": [{"id": 0, "children": [[0], [1]]}], "equivalence": []}
    images = {0: tmp_path / "m0.png"}
    images[0].write_bytes(b"png")

    def runner(cell, name, **kw):
        return AssemblyRunner(port=cell, record=RunRecord(tmp_path / name), meshes=meshes, graph=graph,
                              manual_images=images, arms=["left_arm", "right_arm"], points_per_component=512,
                              pose_source="ground_truth", **kw)

    def cell():
        c = ReachCell(meshes)
        c.reason = reason  # the planner's word for it: no path, or no IK solution for any symmetric target
        c.world["p0"] = make_pose((0.3, 0.0, 0.0))  # every corner of the seat at x > 0.1: the right arm's only
        c.world["p1"] = make_pose((-0.6 - 0.15, 0.0, 0.0))  # the leg stands at x = -0.6: the left arm's only
        del c.world["p2"], c.world["p3"]  # not in this job
        return c

    without = runner(cell(), "no_table").run()  # nowhere to set it down: the step fails with the reason
    assert without["steps_done"] == 0 and without["failed"]["reason"].startswith(reason)

    c = cell()
    r = runner(c, "table", table_size=(1.2, 0.8, 0.05))
    summary = r.run()
    assert summary["steps_done"] == 1, (summary["failed"]["reason"], c.calls)
    assert c.calls[c.calls.index("pick left_arm p1"):] == [
        "pick left_arm p1", "place left_arm p1", "release left_arm", "home left_arm",
        "plan right_arm p1", "pick right_arm p1", "place right_arm p1", "fasten p1 p0", "release right_arm"]
    events = [json.loads(line) for line in (tmp_path / "table" / "events.jsonl").read_text().splitlines()]
    hand = [e for e in events if e["event"] == "hand_over"]
    assert len(hand) == 1 and hand[0]["by"] == "left_arm" and hand[0]["to"] == "right_arm"
    spot = np.asarray(hand[0]["spot"]["position"])
    set_down = transform_points(make_pose(spot, hand[0]["spot"]["orientation"]), meshes[1].centroid[None])[0]
    assert -0.1 < set_down[0] < 0.1 and abs(set_down[1]) <= 0.4  # where both reach, on the table
    assert set_down[0] < 0.1 - 0.02  # clear of the seat (x from 0.1)


def test_bodies_merged_into_a_subassembly_are_no_bodies_of_their_own():
    """The box's slats touch the end panels fastened to its bottom: a port that kept the panels as bodies beside the
    grown base put them in the planning scene twice, and every slat target was in collision with them."""
    from m2s_ros.core.assembly.runner import Body, absorbed

    grown, end_a, end_b, slat = Body("p0", [0, 1, 2]), Body("p1", [1]), Body("p2", [2]), Body("p3", [3])
    assert absorbed([grown, end_a, end_b, slat]) == {"p1", "p2"}
    assert absorbed([Body("p0", [0]), end_a, slat]) == set()


def test_a_step_places_its_parts_bottom_up(tmp_path):
    """A box side: the step lists the upper slat first (identical slats trade targets, so the graph's order says
    nothing); placed first, it would block the way down to the lower one."""
    post = trimesh.creation.box((0.05, 0.3, 0.3))
    post.apply_translation((0, 0, 0.15))
    meshes = {0: post}
    for i, z in ((1, 0.25), (2, 0.08)):  # part 1 above part 2
        slat = trimesh.creation.box((0.012, 0.3, 0.1))
        slat.apply_translation((0.031, 0, z))
        meshes[i] = slat
    graph = {"steps": [{"id": 0, "children": [[0], [1], [2]]}], "equivalence": []}
    image = tmp_path / "m0.png"
    image.write_bytes(b"png")
    cell = FakeCell(meshes)
    AssemblyRunner(port=cell, record=RunRecord(tmp_path / "run"), meshes=meshes, graph=graph,
                   manual_images={0: image}, arms=["left_arm"], points_per_component=512).run()
    places = [c.split()[-1] for c in cell.calls if c.startswith("place")]
    assert places == ["p2", "p1"], cell.calls


def test_identical_legs_leave_each_later_leg_a_slot_an_arm_reaching_it_reaches(tmp_path):
    """A square seat's symmetric variants put the first step's two legs on any side. Two later legs lie where only
    one arm reaches each (far left, far right); the first two lie front and back, which both arms reach: the first
    step takes the front or the back pair of corners, so each later leg has a slot on its own arm's side."""
    seat = trimesh.creation.box((0.3, 0.3, 0.02))
    seat.apply_translation((0, 0, 0.45))
    meshes = {0: seat}
    for i, (x, y) in enumerate([(-0.13, -0.13), (0.13, -0.13), (0.13, 0.13), (-0.13, 0.13)], start=1):
        leg = trimesh.creation.box((0.035, 0.035, 0.44))
        leg.apply_translation((x, y, 0.22))
        meshes[i] = leg
    graph = {"steps": [{"id": 0, "children": [[0], [1], [2]]}, {"id": 1, "children": [[0, 1, 2], [3], [4]]}],
             "equivalence": [[1, 2, 3, 4]]}
    lie = {1: (0.03, 0.26), 2: (-0.03, -0.26), 3: (0.33, -0.04), 4: (-0.33, 0.06)}
    cell = FakeCell(meshes)
    cell.world["p0"] = np.eye(4)
    for k, (x, y) in lie.items():  # lying on the table along y, its centre at (x, y)
        T = make_pose((x, y, 0.0175), Rotation.from_euler("x", 90, degrees=True).as_quat())
        cell.world[f"p{k}"] = T @ make_pose(-meshes[k].centroid)
    placed = {}
    original = cell.place

    def place(arm, body, T):
        placed[body.id] = transform_points(T, meshes[int(body.id[1:])].centroid[None])[0]
        original(arm, body, T)

    cell.place = place
    r = AssemblyRunner(port=cell, record=RunRecord(tmp_path / "run"), meshes=meshes, graph=graph, manual_images={},
                       arms=["left_arm", "right_arm"], points_per_component=512, pose_source="ground_truth",
                       arm_bases={"left_arm": (-0.55, 0.0), "right_arm": (0.55, 0.0)}, reach=0.68)
    assert r.run()["steps_done"] == 2
    first = np.sign([placed["p1"][1], placed["p2"][1]])
    assert first[0] == first[1], placed  # one pair of corners: front or back, not one side of the table
    # the later legs each went to the corner on their own side
    assert placed["p3"][0] > 0 > placed["p4"][0], placed


def test_the_arm_nearest_to_a_part_and_its_slot_together_is_tried_first(tmp_path):
    """A leg lying in the middle at the back, both arms reach it; its slot is on the right: the right arm first
    (the left one would place it at the edge of its reach). Without the arms' bases: the part's side decides."""
    meshes = _stool()
    T_lie = make_pose((-0.16, 0.15, 0.02))  # leg 1's centre at (-0.01, 0.30): both arms reach it
    slot = make_pose((0.3, 0.1, 0.0))  # its centre placed at (0.45, 0.25)
    bases = {"left_arm": (-0.55, 0.0), "right_arm": (0.55, 0.0)}
    r = AssemblyRunner(port=FakeCell(meshes), record=RunRecord(tmp_path / "a"), meshes=meshes, graph=GRAPH,
                       manual_images={}, arms=["left_arm", "right_arm"], arm_bases=bases, reach=0.68)
    body = r.bodies["p1"]
    assert r.arm_preference(body, T_lie, slot) == ["right_arm", "left_arm"]
    assert r.arm_preference(body, T_lie, make_pose((-0.3, 0.1, 0.0)) @ T_lie) == ["left_arm", "right_arm"]
    plain = AssemblyRunner(port=FakeCell(meshes), record=RunRecord(tmp_path / "b"), meshes=meshes, graph=GRAPH,
                           manual_images={}, arms=["left_arm", "right_arm"])
    centre_x = transform_points(T_lie, meshes[1].vertices).mean(0)[0]
    assert plain.arm_preference(body, T_lie, slot)[0] == ("left_arm" if centre_x < 0 else "right_arm")


def test_a_loose_base_is_the_identical_part_lying_between_the_arms(tmp_path):
    """Two identical frames: perception named the one standing far off (in a rack) as the first step's base. The
    step is built on the one lying between the arms; the two trade identities, and the part placed on the base
    goes next to the frame in the middle."""
    frame = trimesh.creation.box((0.035, 0.29, 0.45))
    meshes = {1: frame.copy().apply_translation((-0.125, 0, 0.225)), 2: frame.copy().apply_translation((0.125, 0, 0.225)),
              3: trimesh.creation.box((0.22, 0.03, 0.16)).apply_translation((0, -0.13, 0.2))}
    graph = {"steps": [{"id": 0, "children": [[2], [3]]}, {"id": 1, "children": [[2, 3], [1]]}],
             "equivalence": [[1, 2]]}
    cell = FakeCell(meshes)
    cell.world["p1"] = make_pose((0.125, 0.0, 0.0))  # p1's shape in the middle of the table, where p2's would be
    cell.world["p2"] = make_pose((0.3, 0.47, 0.0))  # p2's shape far right, at the back (a rack)
    cell.world["p3"] = make_pose((-0.3, -0.2, 0.0))
    placed = {}
    original = cell.place

    def place(arm, body, T):
        placed.setdefault(body.id, transform_points(T, meshes[int(body.id[1:])].centroid[None])[0])
        original(arm, body, T)

    cell.place = place
    r = AssemblyRunner(port=cell, record=RunRecord(tmp_path / "run"), meshes=meshes, graph=graph, manual_images={},
                       arms=["left_arm", "right_arm"], points_per_component=512, pose_source="ground_truth",
                       arm_bases={"left_arm": (-0.55, 0.0), "right_arm": (0.55, 0.0)}, reach=0.68)
    r.run_step(r.steps[0], 2)
    # the backrest's place is beside the frame in the middle (shape centre at the origin), not the rack's
    assert np.linalg.norm(placed["p3"][:2]) < 0.2 and np.linalg.norm(placed["p3"][:2] - (0.425, 0.47)) > 0.4, placed
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "base_swapped" and e["twin"] == "p1" for e in events)
