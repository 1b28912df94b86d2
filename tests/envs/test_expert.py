"""Scripted LIBERO expert: pure geometry helpers, and real-simulator episodes (``-m libero``)."""

from __future__ import annotations

import numpy as np
import pytest

from stemvla.envs.expert import (
    SUITE_MAX_STEPS,
    JointGoal,
    PlaceGoal,
    _clearance,
    _mat_to_axis_angle,
    _rot_z,
    _yaw_for_closing_axis,
    parse_goals,
    parse_place_goals,
)


def test_parse_place_goals():
    goals = parse_place_goals([["on", "akita_black_bowl_1", "plate_1"], ["In", "milk_1", "basket_1_region"]])
    assert goals == [
        PlaceGoal("on", "akita_black_bowl_1", "plate_1"),
        PlaceGoal("in", "milk_1", "basket_1_region"),
    ]
    with pytest.raises(NotImplementedError, match="turnon"):
        parse_place_goals([["Turnon", "flat_stove_1"]])


def test_parse_goals_orders_knobs_first_and_closing_last():
    goals = parse_goals([["Close", "cab_1_region"], ["In", "bowl_1", "cab_1_region"], ["Turnon", "stove_1"]])
    assert goals == [
        JointGoal("turnon", "stove_1"),
        PlaceGoal("in", "bowl_1", "cab_1_region"),
        JointGoal("close", "cab_1_region"),
    ]
    with pytest.raises(NotImplementedError, match="Turnoff"):
        parse_goals([["Turnoff", "stove_1"]])


def test_parse_goals_opens_before_placing():
    goals = parse_goals([["In", "bowl_1", "cab_1_top_region"], ["Open", "cab_1_middle_region"]])
    assert goals == [JointGoal("open", "cab_1_middle_region"), PlaceGoal("in", "bowl_1", "cab_1_top_region")]


def test_yaw_for_closing_axis_is_symmetric_and_near_current():
    # fingers close along world y at yaw 0 (the grip site's x axis)
    assert _yaw_for_closing_axis(np.array([0.0, 1.0]), 0.0) == pytest.approx(0.0)
    assert abs(_yaw_for_closing_axis(np.array([0.0, -1.0]), 0.1)) < 1e-9  # same axis, other sign
    yaw = _yaw_for_closing_axis(np.array([1.0, 0.0]), 1.0)
    assert abs(abs(yaw) - np.pi / 2) < 1e-9 and yaw > 0


def test_mat_to_axis_angle_roundtrip():
    for yaw in (0.0, 0.3, -2.0, np.pi - 1e-3):
        assert _mat_to_axis_angle(_rot_z(yaw)) == pytest.approx([0, 0, yaw], abs=1e-6)


def test_settle_refuses_fresh_placements_without_hard_reset():
    from types import SimpleNamespace

    from stemvla.envs.expert import settle

    env = SimpleNamespace(env=SimpleNamespace(hard_reset=False))
    with pytest.raises(ValueError, match="hard_reset=True"):
        settle(env, None)


def test_clearance_to_boxes():
    boxes = np.array([[0.0, 0.0, 1.0, 1.0]])
    assert _clearance(np.array([0.5, 0.5]), boxes) == 0.0
    assert _clearance(np.array([2.0, 0.5]), boxes) == pytest.approx(1.0)
    assert _clearance(np.array([0.0, 0.0]), np.zeros((0, 4))) == float("inf")


@pytest.mark.libero
@pytest.mark.parametrize("task_id", [1, 4])  # cream cheese (flat box) and ketchup (tall bottle)
def test_expert_succeeds_on_libero_object(task_id):
    from stemvla.envs.expert import load_init_states, make_expert_env, run_expert_episode

    env = make_expert_env("libero_object", task_id)
    try:
        result = run_expert_episode(
            env, load_init_states("libero_object", task_id)[0], SUITE_MAX_STEPS["libero_object"]
        )
    finally:
        env.close()
    assert result.success, (
        f"expert failed on libero_object task {task_id}; phases {sorted(set(result.phases))}"
    )
    assert result.actions.shape == (result.num_steps, 7)
    assert np.abs(result.actions).max() <= 1.0
    assert result.states.shape[0] == result.num_steps
    assert result.success_step == result.num_steps - 1


def test_correlated_noise_is_seeded_with_the_asked_std():
    from stemvla.envs.expert import correlated_noise

    a, b = correlated_noise(4000, 0.2, seed=1), correlated_noise(4000, 0.2, seed=1)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (4000, 6)
    np.testing.assert_allclose(a[:, :3].std(0), 0.2, rtol=0.25)
    np.testing.assert_allclose(a[:, 3:].std(0), 0.1, rtol=0.25)
    lag1 = np.corrcoef(a[:-1, 0], a[1:, 0])[0, 1]
    assert 0.8 < lag1 < 0.97  # correlated over ~10 steps, so it survives the controller's lag


@pytest.mark.libero
def test_dart_noise_perturbs_execution_and_keeps_clean_labels():
    from stemvla.envs.expert import load_init_states, make_expert_env, run_expert_episode

    env = make_expert_env("libero_object", 0)
    try:
        init = load_init_states("libero_object", 0)[0]
        clean = run_expert_episode(env, init, SUITE_MAX_STEPS["libero_object"])
        noisy = run_expert_episode(
            env, init, SUITE_MAX_STEPS["libero_object"], action_noise=0.2, noise_seed=0
        )
    finally:
        env.close()
    assert clean.executed_actions is None
    assert noisy.success  # the closed-loop expert corrects the drift
    executed, labels = noisy.executed_actions, noisy.actions
    assert executed.shape == labels.shape
    np.testing.assert_array_equal(executed[:, 6], labels[:, 6])  # the gripper is not perturbed
    assert np.abs(executed[:, :3] - labels[:, :3]).mean() > 0.05
    assert np.abs(executed).max() <= 1.0
    # the states follow the noisy execution: they leave the clean trajectory
    n = min(len(clean.states), len(noisy.states))
    assert np.abs(noisy.states[:n] - clean.states[:n]).max() > 1e-3


@pytest.mark.libero
def test_drop_placement_releases_above_the_basket_rim_and_succeeds():
    from stemvla.envs.expert import (
        ExpertConfig,
        Phase,
        ScriptedExpert,
        load_init_states,
        make_expert_env,
        settle,
    )

    env = make_expert_env("libero_object", 0)
    try:
        settle(env, load_init_states("libero_object", 0)[0], 10)
        expert = ScriptedExpert(env, ExpertConfig(drop_height=0.02))
        expert.reset()
        goal = expert.goals[0]
        gap, success = None, False
        for _ in range(SUITE_MAX_STEPS["libero_object"]):
            if gap is None and expert.phase == Phase.RELEASE:  # the hand opens now
                bottom = expert._points(goal.obj)[..., 2].min()
                gap = bottom - expert._container_rim(goal)
            env.step(expert.act())
            if env.check_success():
                success = True
                break
    finally:
        env.close()
    assert gap is not None and success
    assert 0.005 < gap < 0.035, f"released {gap:.3f} m above the rim, asked 0.02"


def _run_until_success(env, expert, max_steps: int, on_step=None) -> bool:
    """Step ``expert`` in ``env`` until the task's own check holds (True) or ``max_steps`` pass;
    ``on_step(expert)`` runs before each action, so a test can record phases or poses."""
    for _ in range(max_steps):
        if on_step is not None:
            on_step(expert)
        env.step(expert.act())
        if env.check_success():
            return True
    return False


@pytest.mark.libero
def test_expert_opens_the_middle_drawer_past_the_open_check():
    """LIBERO-Goal task 0: the handle is grasped from the front and pulled; the joint ends past LIBERO's
    "open" threshold (-0.14 on the wooden cabinet) and the task's own check holds."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_goal", 0)
    try:
        settle(env, load_init_states("libero_goal", 0)[0])
        expert = ScriptedExpert(env)
        expert.reset()
        joint = expert._joint_of("wooden_cabinet_1_middle_region")
        q0 = expert._qpos(joint)
        phases = set()
        success = _run_until_success(
            env, expert, SUITE_MAX_STEPS["libero_goal"], lambda e: phases.add(e.phase.value)
        )
        q = expert._qpos(joint)
    finally:
        env.close()
    assert abs(q0) < 0.005, f"the drawer starts open ({q0:.3f})"
    assert success and q < -0.14, f"drawer at {q:.3f}, phases {sorted(phases)}"
    assert {"push_reach", "push_grasp", "push"} <= phases


@pytest.mark.libero
def test_in_goal_into_a_closed_drawer_opens_it_first():
    """LIBERO-Goal task 3 states only ``(In bowl top_region)``: the expert opens the top drawer first,
    just far enough for the bowl, and places the bowl where the drawer sticks out of the cabinet."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_goal", 3)
    try:
        np.random.seed(0)  # reset() re-places the cabinet from np.random: some poses need a `clear` first
        settle(env, load_init_states("libero_goal", 3)[0])
        expert = ScriptedExpert(env)
        expert.reset()
        region = "wooden_cabinet_1_top_region"
        assert [type(g).__name__ for g in expert.goals] == ["JointGoal", "PlaceGoal"]
        assert expert.goals[0].predicate == "open" and expert.goals[0].room > 0.1
        joint = expert._joint_of(region)
        for _ in range(120):  # the open takes about 100 steps
            env.step(expert.act())
            if expert.phase.value == "approach":
                break
        q = expert._qpos(joint)
        assert q < -0.1, f"the top drawer opened only to {q:.3f}"
        # the place target is in the part of the drawer outside the cabinet: in front of the region centre
        out = expert._drawer_out(region)
        target = expert._target_xy(expert.goals[1])
        site = env.env.sim.data.get_site_xpos(region)[:2]
        assert float((target - site) @ out[:2]) > 0.0
    finally:
        env.close()


@pytest.mark.libero
def test_object_under_the_drawer_to_open_is_slid_out_of_its_way_first():
    """LIBERO-Goal task 3, init state 4: the bowl stands 7 cm in front of the cabinet, where the open top
    drawer would stand over it. The expert first drags it out of the way on the table (``clear``), then
    opens the drawer and puts the bowl in, within the step limit."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_goal", 3)
    try:
        np.random.seed(4)
        settle(env, load_init_states("libero_goal", 3)[4])
        expert = ScriptedExpert(env)
        expert.reset()
        assert [g.predicate for g in expert.goals] == ["clear", "open", "in"]
        bowl = expert.goals[0].obj
        start = expert._body_pos(bowl)
        shift = expert._clear_shift[expert.goals[0]]
        assert 0.01 <= np.linalg.norm(shift) <= 0.16
        phases, moved, success = [], None, False
        for _ in range(SUITE_MAX_STEPS["libero_goal"]):
            phases.append(expert.phase.value)
            env.step(expert.act())
            if moved is None and expert.goals[expert._goal_idx].predicate == "open":
                moved = expert._body_pos(bowl) - start  # the clear is done
            if env.check_success():
                success = True
                break
    finally:
        env.close()
    assert moved is not None and abs(moved[2]) < 0.01, "the bowl was lifted, not slid"
    # the bowl followed the planned slide (within 2 cm), on the table
    assert np.linalg.norm(moved[:2] - shift) < 0.02, f"bowl moved {moved[:2]}, planned {shift}"
    assert success, f"not solved; phases {sorted(set(phases))}"
    assert "slide" in phases and "push" in phases


@pytest.mark.libero
def test_bottom_drawer_is_pushed_shut_with_the_hand_pitched():
    """LIBERO-10 task 3, init state 0: the bowl goes into the open bottom drawer, which is then pushed shut.
    Top-down at the bottom drawer's front, the forearm landed on the cabinet's top 5 cm short of closed; the
    pitched hand keeps it in front of the cabinet and the drawer closes past LIBERO's check."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_10", 3)
    try:
        np.random.seed(0)
        settle(env, load_init_states("libero_10", 3)[0])
        expert = ScriptedExpert(env)
        expert.reset()
        assert [g.predicate for g in expert.goals][-1] == "close"
        joint = expert._joint_of("white_cabinet_1_bottom_region")
        tilts = []

        def record_tilt(e) -> None:
            if e.phase.value == "push":
                tilts.append(e._tilt())

        success = _run_until_success(env, expert, SUITE_MAX_STEPS["libero_10"], record_tilt)
        q = expert._qpos(joint)
    finally:
        env.close()
    assert success and q > 0.0, f"success {success}, drawer at {q:.3f}"
    assert tilts and 0.6 < float(np.median(tilts)) < 1.0, "the hand did not push pitched (~45 degrees)"


@pytest.mark.libero
def test_basket_stays_down_while_both_objects_go_in():
    """LIBERO-10 task 1, init state 9: the init state where the palm (21 cm, wider than the 17 cm basket)
    used to wedge between the walls and lift the basket on the retreat. Aimed at the middle between
    the walls, the hand now clears them; both objects end in the basket and the basket never leaves
    the table. (The unhook that put a lifted basket down stays in the expert as a fallback; no init
    state known to trigger it is left to test it on.)"""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_10", 1)
    try:
        np.random.seed(9)
        settle(env, load_init_states("libero_10", 1)[9])
        expert = ScriptedExpert(env)
        expert.reset()
        floor = expert._body_pos("basket_1")[2]
        rise, success = 0.0, False
        for _ in range(SUITE_MAX_STEPS["libero_10"]):
            env.step(expert.act())
            rise = max(rise, expert._body_pos("basket_1")[2] - floor)
            if env.check_success():
                success = True
                break
    finally:
        env.close()
    assert success and rise < 0.01, f"success {success}, basket rose {rise:+.3f} m"


@pytest.mark.libero
def test_plate_is_dragged_into_the_region_in_front_of_the_stove():
    """LIBERO-Goal task 5, init state 0: the plate (too wide for the fingers, too flat for a rim grasp) is
    dragged over the table by the closed fingertips pressed on its floor, and ends in the region; the
    task's own check holds within the step limit."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_goal", 5)
    try:
        np.random.seed(0)
        settle(env, load_init_states("libero_goal", 5)[0])
        expert = ScriptedExpert(env)
        expert.reset()
        assert [g.predicate for g in expert.goals] == ["drag"]
        z0 = expert._body_pos("plate_1")[2]
        phases, rises = set(), [0.0]

        def record(e) -> None:
            phases.add(e.phase.value)
            rises.append(float(e._body_pos("plate_1")[2] - z0))

        success = _run_until_success(env, expert, SUITE_MAX_STEPS["libero_goal"], record)
        rise = max(rises)
    finally:
        env.close()
    assert success, f"phases {sorted(phases)}"
    assert "push" in phases and "approach" not in phases, "the plate was not dragged"
    assert rise < 0.005, f"the plate tipped up {rise:.3f} m"


@pytest.mark.libero
def test_frying_pan_is_grasped_across_its_handle_beside_the_moka_pot():
    """LIBERO-90 task 18, init state 3: the pan's top is its handle, a bar along the radius; closed along
    it (as a rim wall is), the fingers met past its end. Grasped across, turned so that the palm misses
    the moka pot standing by the handle, the pan is lifted and put on the stove."""
    from stemvla.envs.expert import load_init_states, make_expert_env, run_expert_episode

    env = make_expert_env("libero_90", 18)
    try:
        np.random.seed(3)  # the reset's fixture placement (the stove)
        result = run_expert_episode(env, load_init_states("libero_90", 18)[3], SUITE_MAX_STEPS["libero_90"])
    finally:
        env.close()
    assert result.success, f"phases {sorted(set(result.phases))}"
    assert result.phases.count("grasp") < 30, "the pan was grasped more than once"


def _noisy_episodes(suite: str, task: int) -> list:
    """The expert on init states 0 and 1 of ``suite`` task ``task`` under DART noise 0.2 (the demos'),
    seeded: the reset's fixture placement draws from the global NumPy RNG (the microwave, a cabinet
    move by ~1 cm)."""
    from stemvla.envs.expert import load_init_states, make_expert_env, run_expert_episode

    env = make_expert_env(suite, task)
    try:
        results = []
        for i in (0, 1):
            np.random.seed(i)
            init = load_init_states(suite, task)[i]
            results.append(
                run_expert_episode(env, init, SUITE_MAX_STEPS[suite], action_noise=0.2, noise_seed=i)
            )
        return results
    finally:
        env.close()


@pytest.mark.libero
@pytest.mark.parametrize(("task", "phase"), [(33, "push"), (35, "push_grasp")])
def test_microwave_door_is_pushed_shut_and_pulled_open(task: int, phase: str):
    """LIBERO-90 task 33 (close the microwave) and 35 (open it), init states 0 and 1 under DART noise
    0.2: the closed fingertips push the hinged door's outer face along its arc; for the open, the
    hand grasps the handle bar's top and pulls it along the arc, until LIBERO's own check holds."""
    for r in _noisy_episodes("libero_90", task):
        assert r.success, f"phases {sorted(set(r.phases))}"
        assert phase in r.phases and len(r.actions) < 150


@pytest.mark.libero
def test_object_into_a_covered_cavity_raises_naming_it():
    """LIBERO-10 task 9 puts the mug into the microwave, under its ceiling, where the top-down carry cannot
    go: ``reset`` raises at once, naming the region, instead of leaving the mug on the microwave's top."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_10", 9)
    try:
        settle(env, load_init_states("libero_10", 9)[0])
        with pytest.raises(NotImplementedError, match="'microwave_1_heating_region' \\(under a ceiling"):
            ScriptedExpert(env).reset()
    finally:
        env.close()


@pytest.mark.libero
def test_drawer_opens_under_dart_noise():
    """LIBERO-Goal task 0 with DART noise 0.2 (``generate_demos --action-noise 0.2``): the drift must not
    make the hand close on nothing in front of the handle and pull for the whole timeout. The reach goes
    back onto its line first, and a hand that holds no handle lets go and grasps it again."""
    for r in _noisy_episodes("libero_goal", 0):
        assert r.success, f"phases {sorted(set(r.phases))}"
        assert r.phases.count("push") < 60  # no pull that times out holding nothing


@pytest.mark.libero
def test_book_goes_upright_into_the_narrow_front_compartment_of_the_caddy():
    """LIBERO-90 task 73, init state 0: the book is lowered to the compartment's floor (the support ray
    cast passes the arm's and the book's geoms above it), turned on the way so that its long side runs
    along the compartment's, centred between the walls, and the task's own check holds."""
    from stemvla.envs.expert import ScriptedExpert, load_init_states, make_expert_env, settle

    env = make_expert_env("libero_90", 73)
    try:
        np.random.seed(0)
        settle(env, load_init_states("libero_90", 73)[0])
        expert = ScriptedExpert(env)
        expert.reset()
        (goal,) = expert.goals
        assert goal.target == "desk_caddy_1_front_contain_region"
        spans = []

        def record(e) -> None:
            if e.phase.value in ("lower", "release"):
                pts = e._points("black_book_1").reshape(-1, 3)[:, :2]
                spans.append(np.ptp(pts, axis=0))

        success = _run_until_success(env, expert, SUITE_MAX_STEPS["libero_90"], record)
    finally:
        env.close()
    assert success
    span_x, span_y = spans[-1]  # the book's footprint as it went in
    assert span_y > 2 * span_x, f"the book went in {span_x:.3f} m along x, {span_y:.3f} m along y"
