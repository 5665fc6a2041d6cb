"""MotionPlanner: pick and place with checked trajectories, reasons for unreachable targets, two arms."""
import numpy as np
import pytest

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import make_pose, pose_from_rpy
from m2s_ros.core.planning.collision import CoalChecker
from m2s_ros.core.planning.grasps import grasp_candidates
from m2s_ros.core.planning.planner import Holding, MotionPlanner, PlanningScene, ScenePart
from m2s_ros.core.planning.rrt import densify, seed_ompl
from m2s_ros.core.planning.trajectory import check_limits

seed_ompl(3)
OFF = np.array([0.1, 0.2, 0.3])  # part geometry away from its mesh frame origin (an assembled item's frame)


def box(ext, off=OFF):
    e = np.asarray(ext) / 2
    return np.array([[sx * e[0], sy * e[1], sz * e[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) + off


def at(xyz, yaw):
    return pose_from_rpy(xyz, [0, 0, yaw]) @ make_pose(-OFF)


@pytest.fixture(scope="module")
def planner():
    cell = CellConfig.load()
    return cell, MotionPlanner(cell)


def scene(cell):
    return PlanningScene(
        {"stick": ScenePart("stick", at([-0.15, 0.15, 0.015], 0.5), [box([0.4, 0.03, 0.03])]),
         "board": ScenePart("board", at([0.2, -0.15, 0.1], 0.3), [box([0.3, 0.02, 0.2])])},
        arm_states={a: c.home for a, c in cell.arms.items()})


def all_trajs(plan):
    return [t for t in (getattr(plan, k, None) for k in ("approach", "grasp", "lift", "carry", "insert", "retreat")) if t]


def test_grasp_heuristics():
    stick = box([0.4, 0.03, 0.03], np.zeros(3)) + [0, 0, 0.015]
    g = grasp_candidates(stick)[0]
    assert g.kind == "stick_top"
    assert np.allclose(g.approach, [0, 0, -1])  # top-down
    assert abs(g.T_world_tool[:3, 1] @ [1, 0, 0]) < 1e-6  # closing across the stick, not along it
    assert g.width == pytest.approx(0.03)
    board = box([0.3, 0.02, 0.2], np.zeros(3)) + [0, 0, 0.1]  # standing on its long edge
    g = grasp_candidates(board)[0]
    assert g.kind == "board_edge" and np.allclose(g.approach, [0, 0, -1], atol=1e-6)
    assert g.T_world_tool[2, 3] == pytest.approx(0.2 - 0.03)  # 3 cm below the top surface
    assert abs(g.T_world_tool[:3, 1] @ [0, 1, 0]) == pytest.approx(1.0)  # closing across the thickness
    assert grasp_candidates(box([0.3, 0.2, 0.15], np.zeros(3))) == []  # wider than the gripper everywhere


def test_pick_and_place(planner):
    cell, mp = planner
    sc = scene(cell)
    for arm, part, target in [("left_arm", "stick", at([-0.05, 0.28, 0.015], 1.4)),
                              ("right_arm", "board", at([0.25, 0.22, 0.1], -0.4))]:
        q0 = cell.arms[arm].home
        pick = mp.plan_pick(arm, part, sc, q0)
        assert pick.ok, (pick.reason, pick.message)
        assert np.allclose(pick.approach.q[0], q0)
        # the part's pose in the tool frame reproduces its world pose at the grasp
        kin = mp.kin[arm]
        assert np.allclose(kin.fk(pick.grasp.q[-1]) @ pick.T_tool_mesh, sc.parts[part].T_world_mesh, atol=2e-3)
        place = mp.plan_place(arm, Holding(part, pick.T_tool_mesh, pick.width), target, sc, pick.q_end)
        assert place.ok, (place.reason, place.message)
        assert np.allclose(kin.fk(place.insert.q[-1]) @ pick.T_tool_mesh, target, atol=2e-3)
        for t in all_trajs(pick) + all_trajs(place):
            assert not check_limits(t, cell.limits)
            assert t.duration >= t.bound - 1e-9
        # the carry never collides, checked finely with the part attached
        from m2s_ros.core.planning.collision import CollisionScene, HeldPart, OtherArm, table_body

        held = HeldPart(sc.parts[part].body(), pick.T_tool_mesh)
        held.body.T_world_body = np.eye(4)
        others = [ScenePart(k, v.T_world_mesh, v.meshes).body() for k, v in sc.parts.items() if k != part]
        other = [a for a in cell.arms if a != arm][0]
        checker = CoalChecker(kin, CollisionScene([table_body(cell.table_size)] + others, held=held,
                                                  gripper=pick.gripper_closed,
                                                  other_arms=[OtherArm(mp.kin[other], [cell.arms[other].home])]))
        assert not any(checker.in_collision(q) for q in densify(place.carry.q, 0.002))


def test_unreachable_gives_reasons(planner):
    cell, mp = planner
    sc = scene(cell)
    sc.parts["far"] = ScenePart("far", at([1.5, 0.0, 0.015], 0.0), [box([0.3, 0.03, 0.03])])
    sc.parts["wide"] = ScenePart("wide", at([-0.1, -0.2, 0.1], 0.0), [box([0.3, 0.2, 0.2])])
    # a board lying flat on the table: its edges cannot be taken without a finger under it
    sc.parts["flat"] = ScenePart("flat", at([-0.25, -0.05, 0.01], 0.0), [box([0.3, 0.2, 0.02])])
    q0 = cell.arms["left_arm"].home
    assert mp.plan_pick("left_arm", "far", sc, q0).reason == "no_grasp"
    assert mp.plan_pick("left_arm", "wide", sc, q0).reason == "no_grasp"
    assert mp.plan_pick("left_arm", "flat", sc, q0).reason == "no_grasp"
    assert mp.plan_pick("left_arm", "nothing", sc, q0).reason == "unknown_part"
    assert mp.plan_pick("middle_arm", "stick", sc, q0).reason == "unknown_arm"
    T = np.eye(4)
    T[:3, 3] = [1.2, 0.0, 0.3]
    assert mp.plan_move("left_arm", sc, q0, goal_pose=T).reason == "no_ik"
    bad = np.array([0.0, 1.5, -0.2, 0.0, 0.0, 0.0])  # into the table
    assert mp.plan_move("left_arm", sc, q0, goal_joints=bad).reason == "goal_in_collision"
    assert mp.plan_move("left_arm", sc, bad, goal_joints=q0).reason == "start_in_collision"


def test_other_arm_motion_is_avoided(planner):
    cell, mp = planner
    sc = PlanningScene(arm_states={a: c.home for a, c in cell.arms.items()})
    down = np.diag([1.0, -1.0, -1.0, 1.0])
    T = down.copy()
    T[:3, 3] = [0.0, 0.0, 0.25]
    right = mp.plan_move("right_arm", sc, cell.arms["right_arm"].home, goal_pose=T)
    assert right.ok, right.message
    sc.arm_motions["right_arm"] = right.path  # the right arm is about to move there
    left = mp.plan_move("left_arm", sc, cell.arms["left_arm"].home, goal_pose=T)
    assert not left.ok and left.reason == "goal_in_collision"
    T2 = down.copy()
    T2[:3, 3] = [-0.3, 0.25, 0.2]
    left = mp.plan_move("left_arm", sc, cell.arms["left_arm"].home, goal_pose=T2)
    assert left.ok, left.message


def test_insertion_contact_only_with_mating_parts(planner):
    cell, mp = planner
    sc = scene(cell)
    # a base block; the stick's target presses 2 mm into its top face (a press fit)
    sc.parts["base"] = ScenePart("base", at([-0.2, -0.25, 0.03], 0.0), [box([0.3, 0.1, 0.06])])
    q0 = cell.arms["left_arm"].home
    pick = mp.plan_pick("left_arm", "stick", sc, q0)
    assert pick.ok, pick.message
    held = Holding("stick", pick.T_tool_mesh, pick.width)
    target = at([-0.2, -0.25, 0.06 + 0.015 - 0.002], 0.0)
    blocked = mp.plan_place("left_arm", held, target, sc, pick.q_end)
    assert not blocked.ok and blocked.reason in ("goal_in_collision", "straight_path_in_collision")
    ok = mp.plan_place("left_arm", held, target, sc, pick.q_end, mating=["base"])
    assert ok.ok, (ok.reason, ok.message)


def _fastened_pair(sc, base, member):
    """Two boxes, (name, centre, extents) each, the second fastened to the first."""
    sc.parts[base[0]] = ScenePart(base[0], at(base[1], 0.0), [box(base[2])])
    sc.parts[member[0]] = ScenePart(member[0], at(member[1], 0.0), [box(member[2])], fastened_to=[base[0]])


def _picked_stick(cell, mp, sc):
    """The left arm's pick of the scene's stick from home, and what it then holds."""
    pick = mp.plan_pick("left_arm", "stick", sc, cell.arms["left_arm"].home)
    assert pick.ok, pick.message
    return pick, Holding("stick", pick.T_tool_mesh, pick.width)


def test_insertion_may_touch_every_part_fastened_to_the_mating_part(planner):
    """A part mates with a subassembly: a box's slat goes across the end panels fastened to the bottom, and the
    executive names the subassembly by its base part. The members' contact is allowed too, an outsider's is not."""
    cell, mp = planner
    sc = scene(cell)
    # a block fastened to the base, under where the stick comes to rest: the stick's target presses into it
    _fastened_pair(sc, ("base", [-0.2, -0.25, 0.01], [0.3, 0.1, 0.02]),
                   ("member", [-0.2, -0.25, 0.04], [0.1, 0.1, 0.04]))
    pick, held = _picked_stick(cell, mp, sc)
    target = at([-0.2, -0.25, 0.06 + 0.015 - 0.002], 0.0)
    ok = mp.plan_place("left_arm", held, target, sc, pick.q_end, mating=["base"])
    assert ok.ok, (ok.reason, ok.message)
    sc.parts["member"] = ScenePart("member", at([-0.2, -0.25, 0.04], 0.0), [box([0.1, 0.1, 0.04])])  # not fastened
    blocked = mp.plan_place("left_arm", held, target, sc, pick.q_end, mating=["base"])
    assert not blocked.ok and blocked.reason in ("goal_in_collision", "straight_path_in_collision")


def test_a_part_goes_in_sideways_where_straight_down_passes_through_its_mates(planner):
    """A box's lower slat lies across the end panels' side edges: from above it would pass through their upper
    parts, so it is inserted sideways, towards its mates (two posts fastened together, the stick held between them)."""
    cell, mp = planner
    sc = scene(cell)
    _fastened_pair(sc, ("base", [-0.2, -0.40, 0.075], [0.1, 0.04, 0.15]),
                   ("post", [-0.2, -0.10, 0.075], [0.1, 0.04, 0.15]))
    pick, held = _picked_stick(cell, mp, sc)
    target = at([-0.15 + 0.015 - 0.001, -0.25, 0.05], np.pi / 2)  # 1 mm into both posts' side faces
    down = mp.plan_place("left_arm", held, target, sc, pick.q_end, mating=["base"], insertion_dir=(0, 0, -1))
    assert not down.ok
    res = mp.plan_place("left_arm", held, target, sc, pick.q_end, mating=["base"])
    assert res.ok, (res.reason, res.message)
    np.testing.assert_allclose(res.stats["insertion_dir"], [-1.0, 0.0, 0.0], atol=1e-3)


def test_free_motions_keep_their_padding_where_they_can(planner):
    cell, mp = planner
    post = ScenePart("post", make_pose([0.0, 0.0, 0.0]), [box([0.04, 0.04, 0.4], np.array([-0.25, 0.15, 0.2]))])
    sc = PlanningScene({"post": post}, arm_states={a: c.home for a, c in cell.arms.items()})
    down = np.diag([1.0, -1.0, -1.0, 1.0])
    T = down.copy()
    T[:3, 3] = [-0.25, 0.3, 0.2]  # behind the post, seen from home
    res = mp.plan_move("left_arm", sc, cell.arms["left_arm"].home, goal_pose=T)
    assert res.ok, res.message
    assert res.stats["padding"] == pytest.approx(mp.free_padding) and mp.free_padding >= 0.01
    checker = mp._checker("left_arm", sc)
    clearance = min(checker.min_distance(q) for q in densify(res.trajectory.q, 0.01))
    assert clearance >= mp.free_padding - 2e-3
    # a goal closer to a part than the padding is still reached, planned without it
    pedestal = ScenePart("pedestal", make_pose([0.0, 0.0, 0.0]), [box([0.15, 0.15, 0.1], np.array([-0.25, 0.15, 0.05]))])
    sc = PlanningScene({"pedestal": pedestal}, arm_states={a: c.home for a, c in cell.arms.items()})
    T[:3, 3] = [-0.25, 0.15, 0.1 + 0.01]  # tool point (the finger tips) 1 cm above the pedestal, pointing down
    res = mp.plan_move("left_arm", sc, cell.arms["left_arm"].home, goal_pose=T)
    assert res.ok, res.message
    assert res.stats["padding"] == 0.0


def test_a_reinsertion_from_contact_backs_off_and_goes_in_again_in_straight_lines(planner):
    """The insertion search's try: from where the stick was inserted, against a mate it touches, the carry is one
    short straight tool move (no free motion could start in contact) and the stick ends at the new target."""
    cell, mp = planner
    sc = scene(cell)
    arm, part = "left_arm", "stick"
    target = at([-0.05, 0.28, 0.015], 1.4)
    pick = mp.plan_pick(arm, part, sc, cell.arms[arm].home)
    held = Holding(part, pick.T_tool_mesh, pick.width)
    place = mp.plan_place(arm, held, target, sc, pick.q_end)
    assert place.ok, (place.reason, place.message)
    # a block the stick's end presses into (2 mm) at its target: its mate
    axis = np.array([np.cos(1.4), np.sin(1.4), 0.0])
    end = np.array([-0.05, 0.28, 0.015]) + (0.2 + 0.03 - 0.002) * axis
    sc.parts["block"] = ScenePart("block", at(end, 1.4), [box([0.06, 0.06, 0.03])])
    q_in = place.insert.q[-1]
    shifted = make_pose((0.007, 0.0, 0.0)) @ target
    kin = mp.kin[arm]
    blocked = mp.plan_place(arm, held, shifted, sc, q_in)  # no mate named: in contact, nothing can start
    assert not blocked.ok
    again = mp.plan_place(arm, held, shifted, sc, q_in, mating=["block"], backoff=0.01)
    assert again.ok, (again.reason, again.message)
    assert np.allclose(again.carry.q[0], q_in)
    tool = [kin.fk(q)[:3, 3] for q in again.carry.q]
    assert max(np.linalg.norm(p - tool[0]) for p in tool) < 0.02  # a few mm up and across, not a detour
    assert np.allclose(kin.fk(again.insert.q[-1]) @ pick.T_tool_mesh, shifted, atol=2e-3)
    for t in (again.carry, again.insert, again.retreat):
        assert not check_limits(t, cell.limits)


def test_the_pre_place_pose_clears_mates_the_part_goes_in_beside(planner):
    """An upper slat is lowered past the end panels' outer edges (1 mm clear): 8 cm above its target it would still
    overlap them, and the free carry would end against them. Its pre-place pose is set back until the part clears
    every mate it overlaps across the insertion axis (by CLEAR_MARGIN); away from them the default stays."""
    from m2s_ros.core.geometry import transform_points
    from m2s_ros.core.planning.planner import CLEAR_MARGIN

    cell, mp = planner
    sc = scene(cell)
    _fastened_pair(sc, ("base", [-0.2, -0.40, 0.075], [0.1, 0.04, 0.15]),
                   ("post", [-0.2, -0.10, 0.075], [0.1, 0.04, 0.15]))
    pick, held = _picked_stick(cell, mp, sc)
    stick = box([0.4, 0.03, 0.03])
    target = at([-0.2 - 0.05 - 0.015 - 0.001, -0.25, 0.06], np.pi / 2)  # beside both posts, 9 cm below their tops
    res = mp.plan_place("left_arm", held, target, sc, pick.q_end, mating=["base"], insertion_dir=(0, 0, -1))
    assert res.ok, (res.reason, res.message)
    bottom = transform_points(mp.kin["left_arm"].fk(res.carry.q[-1]) @ held.T_tool_mesh, stick)[:, 2].min()
    assert bottom >= 0.15 + CLEAR_MARGIN - 0.003 and res.stats["preplace"] > mp.preplace
    # it is aimed a little wide of them (1 mm apart by design; the world's capture range takes it in)
    end = mp.kin["left_arm"].fk(res.insert.q[-1]) @ held.T_tool_mesh
    d = end[:3, 3] - target[:3, 3]
    assert np.linalg.norm(d) == pytest.approx(mp.beside_bias, abs=1e-3) and d[0] < -0.002
    away = mp.plan_place("left_arm", held, at([-0.2, -0.25, 0.4], np.pi / 2), sc, pick.q_end, mating=["base"],
                         insertion_dir=(0, 0, -1))
    assert away.ok and "preplace" not in away.stats and "beside_bias" not in away.stats


def test_a_pick_toward_a_place_takes_a_grasp_that_reaches_it(planner):
    """The left arm picks the stick; where it goes next lies at the edge of the left arm's reach, beyond the stick's
    far end. Told where it goes, the pick takes a grasp with which the arm reaches that place, or says no_grasp when
    no grasp does."""
    cell, mp = planner
    sc = scene(cell)
    arm, q0 = "left_arm", cell.arms["left_arm"].home
    near = mp.plan_pick(arm, "stick", sc, q0, toward=[at([-0.15, 0.15, 0.015], 0.5)])
    assert near.ok
    place = at([0.17, 0.0, 0.015], 0.0)  # the stick 0.72 m from the left base: only grasps near its left end reach
    kin = mp.kin[arm]
    reach = lambda T_tool_mesh: kin.ik(place @ np.linalg.inv(T_tool_mesh), q0, n_seeds=4, accept=lambda q: True).q
    plain = mp.plan_pick(arm, "stick", sc, q0)
    toward = mp.plan_pick(arm, "stick", sc, q0, toward=[place])
    assert plain.ok and toward.ok
    assert reach(toward.T_tool_mesh) is not None
    assert reach(plain.T_tool_mesh) is None  # the centre grasp does not reach it: the place made the difference
    assert mp.plan_pick(arm, "stick", sc, q0, toward=[at([1.6, 0.0, 0.015], 0.0)]).reason == "no_grasp"
