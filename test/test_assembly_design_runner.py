"""The runner with an insertion judged by the world (an in-process fake that judges with m2s_ros.core.sim.design):
design errors in every record, matches_design, off_target with nothing fastened, the noisy source, and ground-truth
targets above the table whichever symmetric variant the base was registered in."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from m2s_ros.core.assembly.alignment import pose_error
from m2s_ros.core.assembly.run_record import RunRecord
from m2s_ros.core.assembly.runner import AssemblyRunner, Body, StepFailure, StepSpec
from m2s_ros.core.furniture.generator import demo_stool
from m2s_ros.core.geometry import invert, make_pose, transform_points
from m2s_ros.core.sim.design import Design

GRAPH = {"steps": [{"id": 0, "children": [[0], [1], [2]]}, {"id": 1, "children": [[0, 1, 2], [3]]},
                   {"id": 2, "children": [[0, 1, 2, 3], [4]]}], "equivalence": [[1, 2, 3, 4]]}
LEGS = ["p1", "p2", "p3", "p4"]
# the cell builds the stool upside down: the seat lies on the table, the legs go in from above
T_WORLD_ITEM = make_pose((0.02, -0.01, 0.45), Rotation.from_euler("x", 180, degrees=True).as_quat())


@pytest.fixture(scope="module")
def stool():
    return demo_stool()


@pytest.fixture(scope="module")
def meshes(stool):
    return {i: m for i, m in enumerate(stool.meshes)}


@pytest.fixture(scope="module")
def design(stool):
    return Design.from_meshes({f"p{i}": m for i, m in enumerate(stool.meshes)}, classes=[LEGS],
                              connections=[("p0", leg) for leg in LEGS])


def _lying(mesh, xy, yaw) -> np.ndarray:
    """A leg lying on the table at `xy` (its mesh frame is the item frame: the leg stands in a corner there)."""
    T = make_pose(np.zeros(3), Rotation.from_euler("zy", [yaw, 90], degrees=True).as_quat())
    v = transform_points(T, mesh.vertices)
    return make_pose([xy[0] - v[:, 0].mean(), xy[1] - v[:, 1].mean(), -v[:, 2].min()]) @ T


class DesignCell:
    """Teleports bodies where they are placed; `fasten` is judged against the design as the simulator judges it."""

    judges_insertion = True

    def __init__(self, meshes, design, place_error=None):
        self.meshes, self.design = meshes, design
        self.place_error = place_error  # T applied (about the part's centre) to every placement
        legs = [_lying(meshes[k], xy, yaw) for k, xy, yaw in
                zip((1, 2, 3, 4), [(-0.35, 0.25), (0.35, 0.25), (-0.35, -0.25), (0.35, -0.25)], (0, 30, 60, 90))]
        self.world = {"p0": T_WORLD_ITEM.copy(), **{f"p{k}": T for k, T in zip((1, 2, 3, 4), legs)}}
        self.bodies: dict[str, Body] = {}
        self.calls: list[str] = []

    def _part_poses(self, body: Body) -> dict[str, np.ndarray]:
        return {f"p{p}": self.world[body.id] @ body.offsets[p] for p in body.parts}

    def locate(self, bodies):
        for b in bodies:
            self.bodies[b.id] = b
        return {b.id: self.world[b.id] for b in bodies if b.id in self.world}

    def pick(self, arm, body):
        self.calls.append(f"pick {arm} {body.id}")

    def place(self, arm, body, T):
        self.calls.append(f"place {arm} {body.id}")
        if self.place_error is not None:
            c = transform_points(T, self.meshes[body.parts[0]].centroid[None])[0]
            T = make_pose(c) @ self.place_error @ make_pose(-c) @ T
        self.world[body.id] = T.copy()

    def fasten(self, body, to):
        j = self.design.judge_fastening(f"p{body.parts[0]}", f"p{to.parts[0]}", self._part_poses(body),
                                        self._part_poses(to))
        details = {"judge": "world", "position_error": j.position_error, "angle_error": j.angle_error}
        if not j.ok:
            raise StepFailure("off_target", j.message(), details=details)
        self.calls.append(f"fasten {body.id} {to.id}")
        self.world[body.id] = j.poses[f"p{body.parts[0]}"]
        return {**details, "matches": True, "slot": j.slots[f"p{body.parts[0]}"], "pose": self.world[body.id]}

    def release(self, arm):
        self.calls.append(f"release {arm}")

    def snapshot(self, path):
        Path(path).write_bytes(b"")


def _runner(tmp_path, cell, meshes, name="run", pose_source="ground_truth"):
    return AssemblyRunner(port=cell, record=RunRecord(tmp_path / name), meshes=meshes, graph=GRAPH,
                          manual_images={}, arms=["left_arm", "right_arm"], points_per_component=512,
                          pose_source=pose_source, table_size=(1.2, 0.8, 0.05))


def test_ground_truth_run_matches_the_design_and_records_every_error(tmp_path, meshes, design):
    cell = DesignCell(meshes, design)
    summary = _runner(tmp_path, cell, meshes).run()
    assert summary["steps_done"] == 3 and summary["failed"] is None
    assert summary["matches_design"] is True
    parts = [d for step in summary["design"] for d in step["parts"]]
    assert sorted(d["part"] for d in parts) == LEGS
    assert all(d["matches"] is True and d["position_error_mm"] < 0.01 and d["judge"] == "world" for d in parts)
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert len([e for e in events if e["event"] == "design_check"]) == 4
    assert all(e["design"] and e["matches_design"] for e in events if e["event"] == "step_end")
    assert [e for e in events if e["event"] == "run_end"][0]["matches_design"] is True


@pytest.mark.parametrize("error", [make_pose((0.02, 0.0, 0.0)),
                                   make_pose(np.zeros(3), Rotation.from_euler("x", 10, degrees=True).as_quat())])
def test_a_part_placed_off_its_design_pose_fails_off_target_and_nothing_is_fastened(tmp_path, meshes, design, error):
    cell = DesignCell(meshes, design, place_error=error)
    summary = _runner(tmp_path, cell, meshes).run()
    assert summary["steps_done"] == 0 and summary["failed"]["reason"].startswith("off_target")
    assert summary["matches_design"] is False
    assert not any(c.startswith("fasten") for c in cell.calls)
    refused = summary["design"][0]["parts"][0]
    assert refused["matches"] is False
    assert refused["position_error_mm"] == pytest.approx(20.0, abs=0.5) or refused["angle_error_deg"] == pytest.approx(10.0, abs=0.2)
    assert "release" in cell.calls[-1]  # the arm lets go of a refused part


def test_noisy_poses_complete_no_step(tmp_path, meshes, design):
    cell = DesignCell(meshes, design)
    r = _runner(tmp_path, cell, meshes, pose_source="noisy")
    # the noise is as specified: 50 mm at the part's centre and 20 deg, per part
    comps = r._step_bodies(r.steps[0].components)
    poses = cell.locate(list(r.bodies.values()))
    base = r.bodies["p0"]
    truth = r._ground_truth_targets(comps, base, poses)
    noisy = r._perturbed(r.steps[0], comps, base, truth)
    for c in comps[1:]:
        centre = meshes[c.parts[0]].centroid[None]
        dp = np.linalg.norm(transform_points(noisy[c.id], centre) - transform_points(truth[c.id], centre))
        assert dp == pytest.approx(0.05, abs=1e-9) and pose_error(noisy[c.id], truth[c.id])[1] == pytest.approx(np.radians(20))
    assert r._perturbed(r.steps[0], comps, base, truth)[comps[1].id] == pytest.approx(noisy[comps[1].id])  # seeded
    summary = r.run()
    assert summary["steps_done"] == 0 and summary["matches_design"] is False
    assert not any(c.startswith("fasten") for c in cell.calls)


def test_ground_truth_targets_stay_above_the_table_whichever_variant_the_base_was_registered_in(tmp_path, meshes,
                                                                                                  design):
    """Perception registers the square seat in any of its 8 symmetric poses (it looks the same flipped); the targets
    must still put every leg above the table, at a design pose relative to the seat as it really lies."""
    cell = DesignCell(meshes, design)
    r = _runner(tmp_path, cell, meshes)
    seat_symmetries = design.parts["p0"].symmetries
    assert len(seat_symmetries) == 8
    step = StepSpec(1, 0, [[0], [1], [2]])
    for k, S in enumerate(seat_symmetries):
        poses = {**cell.world, "p0": T_WORLD_ITEM @ S}  # the registered (symmetric) pose of the seat
        comps = r._step_bodies(step.components)
        targets = r.targets_for(step, comps, r.bodies["p0"], poses)
        for c in comps[1:]:
            lowest = transform_points(targets[c.id], meshes[c.parts[0]].vertices)[:, 2].min()
            assert lowest > 0.0, (k, c.id, lowest)
            j = design.judge_fastening(f"p{c.parts[0]}", "p0", {f"p{c.parts[0]}": targets[c.id]}, {"p0": T_WORLD_ITEM})
            assert j.ok and j.position_error < 1e-6, (k, c.id, j.message())
        r._step_bodies(step.components)  # nothing merged: the bodies are as they were


class TwinConfusedCell(DesignCell):
    """Perception that cannot tell identical legs apart: once a leg is fastened, a leg looked for afterwards is
    reported where the first fastened leg stands (or, with `lost`, somewhere else entirely)."""

    def __init__(self, meshes, design, lost=False):
        super().__init__(meshes, design)
        self.fastened: list[str] = []
        self.lost = lost

    def fasten(self, body, to):
        out = super().fasten(body, to)
        self.fastened.append(body.id)
        return out

    def locate(self, bodies):
        from m2s_ros.core.assembly.identity import pose_as_part

        out = super().locate(bodies)
        for b in bodies:
            twins = [f for f in self.fastened if f != b.id]
            if b.id in LEGS and b.id in self.fastened and twins:
                if self.lost:
                    out[b.id] = make_pose((0.0, 0.6, 0.0)) @ out[b.id]
                else:
                    out[b.id] = pose_as_part(self.world[twins[0]], int(twins[0][1:]), b.parts[0], self.meshes)
        return out


def test_a_leg_seen_where_its_fastened_twin_stands_is_not_a_failed_verification(tmp_path, meshes, design):
    summary = _runner(tmp_path, TwinConfusedCell(meshes, design), meshes).run()
    assert summary["steps_done"] == 3 and summary["failed"] is None and summary["matches_design"] is True
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events].count("verify_twin") >= 1
    lost = _runner(tmp_path, TwinConfusedCell(meshes, design, lost=True), meshes, name="lost").run()
    assert lost["failed"]["reason"].startswith("verify_failed"), lost["failed"]


class UnseenFastenedCell(DesignCell):
    """The camera does not see a part once it is fastened (a box's slat, edge-on to it)."""

    def __init__(self, meshes, design):
        super().__init__(meshes, design)
        self.fastened: list[str] = []

    def fasten(self, body, to):
        out = super().fasten(body, to)
        self.fastened.append(body.id)
        return out

    def locate(self, bodies):
        return {k: v for k, v in super().locate(bodies).items() if k not in self.fastened}


def test_a_part_the_camera_does_not_see_once_fastened_keeps_the_worlds_verdict(tmp_path, meshes, design):
    summary = _runner(tmp_path, UnseenFastenedCell(meshes, design), meshes).run()
    assert summary["failed"] is None and summary["matches_design"] is True, summary["failed"]
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events].count("verify_unseen") >= 1


class PressedBaseCell(DesignCell):
    """A part pressed in pushes the clamped seat 5 mm aside; the world fastens it at its design pose relative to the
    seat as it then was, says where that was (base_pose), and the clamp pulls the seat back with the part."""

    PUSH = make_pose((0.005, 0.0, 0.0))

    def fasten(self, body, to):
        seat = self.world[to.id]
        self.world[to.id] = self.PUSH @ seat
        out = super().fasten(body, to)
        out["base_part"], out["base_part_pose"] = to.parts[0], self.world[to.id] @ to.offsets[to.parts[0]]
        self.world[to.id] = seat  # sprung back, and the fastened part with it
        self.world[body.id] = invert(self.PUSH) @ self.world[body.id]
        return out


def test_a_part_is_merged_at_its_design_relation_to_the_base_even_when_pressing_moved_the_base(tmp_path, meshes,
                                                                                              design):
    cell = PressedBaseCell(meshes, design)
    r = _runner(tmp_path, cell, meshes)
    assert r.run()["steps_done"] == 3
    base = r.bodies["p0"]
    assert sorted(base.parts) == [0, 1, 2, 3, 4]
    for leg in (1, 2, 3, 4):  # where the merged offsets put the leg is where it is, up to its symmetry
        legs = design.parts[f"p{leg}"].symmetries
        err = min(pose_error(cell.world["p0"] @ base.offsets[leg] @ S, cell.world[f"p{leg}"])[0] for S in legs)
        assert err < 1e-6, (leg, err)


class SearchingCell(DesignCell):
    """A cell whose arm can back a part off its mate and insert it again (the insertion search's `reinsert`); every
    placement, first or again, lands `place_error` from where it was sent, as a biased estimate would."""

    def __init__(self, meshes, design, place_error=None):
        super().__init__(meshes, design, place_error)
        self.tries: list[np.ndarray] = []

    def reinsert(self, arm, body, T):
        self.tries.append(T.copy())
        self.place(arm, body, T)


def _search_runner(tmp_path, cell, meshes, name="search"):
    return AssemblyRunner(port=cell, record=RunRecord(tmp_path / name), meshes=meshes, graph=GRAPH,
                          manual_images={}, arms=["left_arm", "right_arm"], points_per_component=512,
                          pose_source="ground_truth", table_size=(1.2, 0.8, 0.05), search_step=0.007, search_rings=2)


def test_the_insertion_search_finds_the_slot_a_biased_placement_misses(tmp_path, meshes, design):
    """Every placement lands 12 mm off (outside the 10 mm capture range): the search's rings find the slot, the
    world fastens each leg exactly at its design pose, and the step's later legs go in at their first try."""
    cell = SearchingCell(meshes, design, place_error=make_pose((0.012, 0.0, 0.0)))
    summary = _search_runner(tmp_path, cell, meshes).run()
    assert summary["steps_done"] == 3 and summary["matches_design"] is True, summary["failed"]
    parts = [d for step in summary["design"] for d in step["parts"]]
    assert all(d["matches"] and d["position_error_mm"] < 10.0 for d in parts)  # the error the world took it at
    for leg in LEGS:  # ... and fastened exactly at a design pose
        j = design.judge_fastening(leg, "p0", {leg: cell.world[leg]}, {"p0": cell.world["p0"]})
        assert j.ok and j.position_error < 1e-6
    events = [json.loads(line) for line in (tmp_path / "search" / "events.jsonl").read_text().splitlines()]
    searches = [e for e in events if e["event"] == "insertion_search"]
    assert len(searches) == 4 and all(e["found"] for e in searches)
    # the first leg searched the rings; leg 2 (same step) tried the first leg's correction first and went in
    assert searches[0]["tries"] > 1 and searches[1]["tries"] == 1
    assert searches[1]["offset_mm"] == searches[0]["offset_mm"]
    assert [d["search_tries"] for d in parts] == [e["tries"] for e in searches]  # in the run record too
    from m2s_ros.core.assembly.run_record import design_text

    assert f"in at try {parts[0]['search_tries']} of the insertion search" in design_text(parts[:1])  # the report


def test_a_placement_too_high_is_found_by_a_lowered_layer_of_the_search(tmp_path, meshes, design):
    """Every placement lands 13 mm too high and 8 mm aside: no level offset brings it within the 10 mm capture, the
    layer a search_step lower does; without layers the same step fails off_target."""
    for layers, done in ((1, 3), (0, 0)):
        cell = SearchingCell(meshes, design, place_error=make_pose((0.008, 0.0, 0.013)))
        r = _search_runner(tmp_path, cell, meshes, name=f"high{layers}")
        r.search_layers = layers
        summary = r.run()
        assert summary["steps_done"] == done, summary["failed"]
        if layers:
            events = [json.loads(line) for line in (tmp_path / "high1" / "events.jsonl").read_text().splitlines()]
            first = next(e for e in events if e["event"] == "insertion_search")
            assert first["found"] and first["offset_mm"][2] == -7.0 and first["tries"] >= 19  # after the 18 level ones
        else:
            assert summary["failed"]["reason"].startswith("off_target") and len(cell.tries) == 18


class StoppingCell(SearchingCell):
    """Its arm stops short on the first `stops` re-insertions (pressing the part on a mate: goal not reached)."""

    def __init__(self, meshes, design, place_error=None, stops=1):
        super().__init__(meshes, design, place_error)
        self.stops = stops

    def reinsert(self, arm, body, T):
        if self.stops > 0:
            self.stops -= 1
            self.tries.append(T.copy())
            raise StepFailure("execution_failed", f"{arm} (carry): goal_not_reached: goal not reached within 2.0 s")
        super().reinsert(arm, body, T)


def test_a_search_try_whose_move_stops_short_is_a_blocked_offset_not_a_failed_step(tmp_path, meshes, design):
    """A re-insertion that stops pressing on a mate counts as one more refused offset; the search goes on and finds
    the slot. Past MAX_STOPPED_TRIES such tries in a row the step fails with the arm's reason."""
    from m2s_ros.core.assembly.runner import MAX_STOPPED_TRIES

    cell = StoppingCell(meshes, design, place_error=make_pose((0.012, 0.0, 0.0)), stops=1)
    summary = _search_runner(tmp_path, cell, meshes, name="stop1").run()
    assert summary["steps_done"] == 3, summary["failed"]
    events = [json.loads(line) for line in (tmp_path / "stop1" / "events.jsonl").read_text().splitlines()]
    assert sum(e["event"] == "search_try_stopped" for e in events) == 1
    cell = StoppingCell(meshes, design, place_error=make_pose((0.012, 0.0, 0.0)), stops=MAX_STOPPED_TRIES + 1)
    summary = _search_runner(tmp_path, cell, meshes, name="stopped").run()
    assert summary["steps_done"] == 0 and summary["failed"]["reason"].startswith("execution_failed")
    assert len(cell.tries) == MAX_STOPPED_TRIES + 1


def test_the_insertion_search_does_not_rescue_a_turned_part_and_never_reads_the_worlds_error(tmp_path, meshes,
                                                                                             design):
    """A part turned 10 deg is not taken at any offset: off_target, nothing fastened, the arm lets go. The offsets
    tried are fixed in advance: two different errors give the same sequence of tries."""
    turned = make_pose(np.zeros(3), Rotation.from_euler("x", 10, degrees=True).as_quat())
    runs = []
    for name, error in (("turned", turned), ("far", make_pose((0.05, 0.0, 0.0)))):
        cell = SearchingCell(meshes, design, place_error=error)
        summary = _search_runner(tmp_path, cell, meshes, name=name).run()
        assert summary["steps_done"] == 0 and summary["failed"]["reason"].startswith("off_target")
        assert not any(c.startswith("fasten") for c in cell.calls) and "release" in cell.calls[-1]
        assert len(cell.tries) == 18  # rings of 6 and 12
        runs.append(cell.tries)
        events = [json.loads(line) for line in (tmp_path / name / "events.jsonl").read_text().splitlines()]
        search = next(e for e in events if e["event"] == "insertion_search")
        # the world's error at each refusal is recorded (for diagnosis), one per try
        assert len(search["refusals_mm_deg"]) == 18
        if name == "turned":
            assert all(abs(deg - 10.0) < 0.5 for _mm, deg in search["refusals_mm_deg"])
    for a, b in zip(*runs):
        assert np.allclose(a, b)


class TurnedBaseCell(DesignCell):
    """Perception that, once legs stand in the seat, registers the seat turned a quarter about its axis (the old
    model, two legs of three, fits two other adjacent legs too); it keeps what the runner says of where bodies are."""

    TURN = make_pose(np.zeros(3), Rotation.from_euler("z", 90, degrees=True).as_quat())

    def __init__(self, meshes, design):
        super().__init__(meshes, design)
        self.expected: dict[str, np.ndarray] = {}

    def locate(self, bodies):
        out = super().locate(bodies)
        if len(self.bodies["p0"].parts) > 1 or any(c.startswith("fasten") for c in self.calls):
            c = transform_points(out["p0"], self.meshes[0].centroid[None])[0]
            out["p0"] = make_pose(c) @ self.TURN @ make_pose(-c) @ out["p0"]
        return out

    def expect(self, body_id, T):
        self.expected[body_id] = T.copy()


def test_a_grown_base_is_expected_where_the_world_says_it_is_not_where_its_old_model_was_seen(tmp_path, meshes,
                                                                                                design):
    cell = TurnedBaseCell(meshes, design)
    r = _runner(tmp_path, cell, meshes)
    r.run_step(r.steps[0], 3)
    base = r.bodies["p0"]
    assert sorted(base.parts) == [0, 1, 2] and "p0" in cell.expected
    # the expected pose of the grown seat puts each of its legs where the world has it
    for leg in (1, 2):
        syms = design.parts[f"p{leg}"].symmetries
        err = min(pose_error(cell.expected["p0"] @ base.offsets[leg] @ S, cell.world[f"p{leg}"])[0] for S in syms)
        assert err < 1e-6, (leg, err)


class BiasedSeatCell(SearchingCell):
    """Perception that sees the seat 8 mm off in x (the legs where they are): every target of a step is 8 mm off
    its slot, inside the capture range, and the world snaps each leg to its slot."""

    def locate(self, bodies):
        out = super().locate(bodies)
        out["p0"] = make_pose((0.008, 0.0, 0.0)) @ out["p0"]
        return out


def test_a_part_seen_gone_in_off_its_target_starts_the_next_parts_search_there(tmp_path, meshes, design):
    cell = BiasedSeatCell(meshes, design)
    runner = _search_runner(tmp_path, cell, meshes, name="seen")
    runner.run_step(runner.steps[0], 3)
    # the first leg went in 8 mm from its target and was seen at its slot: the correction is that, across the axis
    assert runner._step_correction is not None
    assert runner._step_correction == pytest.approx([-0.008, 0.0, 0.0], abs=1e-6)
    assert not cell.tries  # nothing needed a search


class SlippingCell(DesignCell):
    """The first pick of `slips` lets the part slip: the port sets it down 3 cm from where it lay and says so."""

    def __init__(self, meshes, design, slips="p1", times=1):
        super().__init__(meshes, design)
        self.slips, self.left = slips, times

    def pick(self, arm, body):
        super().pick(arm, body)
        if body.id == self.slips and self.left > 0:
            self.left -= 1
            self.world[body.id] = make_pose((0.03, 0.0, 0.0)) @ self.world[body.id]
            raise StepFailure("grasp_slipped", f"{body.id} slipped in {arm}'s hand")


def test_a_part_that_slipped_in_the_hand_is_seen_again_and_picked_again(tmp_path, meshes, design):
    cell = SlippingCell(meshes, design)
    summary = _runner(tmp_path, cell, meshes, name="slip").run()
    assert summary["steps_done"] == 3 and summary["matches_design"] is True
    assert sum(c.startswith("pick") and c.endswith(" p1") for c in cell.calls) == 2  # picked again
    events = [json.loads(line) for line in (tmp_path / "slip" / "events.jsonl").read_text().splitlines()]
    assert [e["body"] for e in events if e["event"] == "regrasp"] == ["p1"]
    # twice in a row: the step fails with the reason
    twice = _runner(tmp_path, SlippingCell(meshes, design, times=2), meshes, name="twice").run()
    assert twice["steps_done"] == 0 and twice["failed"]["reason"].startswith("grasp_slipped")


class SlidLegCell(DesignCell):
    """Perception that, once a leg is fastened, registers it slid 100 mm along its own length (as an edge-on slat
    whose end hides behind a panel is); `compare` scores the hypotheses as the test says the image would."""

    def __init__(self, meshes, design, image_prefers_fastened: bool):
        super().__init__(meshes, design)
        self.prefers_fastened = image_prefers_fastened
        self.compared: list[int] = []

    def locate(self, bodies):
        out = super().locate(bodies)
        for b in bodies:
            if b.id in out and any(c == f"fasten {b.id} p0" for c in self.calls) and len(b.parts) == 1:
                axis = out[b.id][:3, :3] @ np.array([0.0, 0.0, 1.0])  # the leg's length (z of its lying frame)
                out[b.id] = make_pose(0.1 * axis) @ out[b.id]
        return out

    def compare(self, body, poses):
        self.compared.append(len(poses))
        fastened, detected = ({"score": 900.0, "n_points": 600}, {"score": 400.0, "n_points": 300})
        if not self.prefers_fastened:
            fastened, detected = detected, fastened
        return [{**fastened, "fitness": 0.9, "seen_through": 0.01}, {**detected, "fitness": 0.8, "seen_through": 0.1}]


@pytest.mark.parametrize("prefers_fastened", [True, False])
def test_a_fastened_part_detected_slid_is_kept_only_when_the_image_prefers_where_it_was_fastened(
        tmp_path, meshes, design, prefers_fastened):
    cell = SlidLegCell(meshes, design, prefers_fastened)
    r = _runner(tmp_path, cell, meshes)
    if prefers_fastened:
        r.run_step(r.steps[0], 3)
        events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
        kept = [e for e in events if e["event"] == "verify_compared"]
        assert len(kept) == 2 and all(e["detected_mm"] > 90 for e in kept)
    else:
        with pytest.raises(StepFailure) as e:
            r.run_step(r.steps[0], 3)
        assert e.value.reason == "verify_failed" and "the image prefers that" in e.value.message
    assert cell.compared and all(n == 2 for n in cell.compared)  # the fastened pose and the detection, one image


class _Killed(BaseException):
    """kill -9 of the executive, as the runner sees it: nothing after it runs."""


@pytest.mark.parametrize("at", ["verified", "second_fasten"])
def test_a_run_killed_after_a_fastening_resumes_with_every_judgement_kept(tmp_path, meshes, design, at):
    """Killed between a step's fastening and its end (or between two of its parts), the resumed run redoes no
    fastened part and still reports every part's judgement: the whole item matches the design."""
    cell = DesignCell(meshes, design)
    phases: list[str] = []

    def progress(k, n, phase, msg):
        phases.append(phase)
        if (at == "verified" and phase == "verified") or (at == "second_fasten" and phases.count("fasten") == 2):
            raise _Killed()

    first = _runner(tmp_path, cell, meshes)
    first.progress = progress
    with pytest.raises(_Killed):
        first.run()
    fastened = [c for c in cell.calls if c.startswith("fasten")]
    summary = _runner(tmp_path, cell, meshes).run()  # the same run record: resumed
    assert summary["steps_done"] == 3 and summary["matches_design"] is True
    assert sorted(d["part"] for step in summary["design"] for d in step["parts"]) == LEGS
    again = [c for c in cell.calls if c.startswith("fasten")][len(fastened):]
    assert not set(again) & set(fastened)  # nothing fastened twice
