"""Grasp planning (``worker.perception.grasp_planning``): a recognition's grasps corrected against the
query's points and the support plane, as ``POST /recognitions`` returns them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from worker.perception.grasp_planning import (
    PR2_GRIPPER,
    Registered,
    SupportPlane,
    approach_tilt,
    centred_lengthwise,
    centred_on_segment,
    clear_of_table,
    level_with_query,
    levelling_transform,
    over_footprint,
    parse_support_plane,
    plan_grasps,
    raised_clear_of_table,
    stood_upright_if_same_height,
    tilt_of,
    upright_transform,
)
from worker.perception.grasps import Grasp

TABLE_Z = 0.70


def top_down(position: list[float] | np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """The tool frame pointing straight down (x to -z), fingers closing across ``yaw`` + 90°."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("z", yaw).as_matrix() @ Rotation.from_euler("y", math.pi / 2).as_matrix()
    pose[:3, 3] = position
    return pose


def test_the_pr2_gripper_defaults_are_the_sim_urdf_s() -> None:
    from robot_bridge.sim.pr2_urdf import GRIPPER_MAX_GAP, PAD_X, TOOL_X

    assert PR2_GRIPPER.max_opening_m == GRIPPER_MAX_GAP
    assert math.isclose(PR2_GRIPPER.pad_tip_past_tool_m, PAD_X - 0.008 + 0.05 / 2 - TOOL_X, abs_tol=1e-9)


def test_a_grasp_into_the_table_is_raised_and_one_from_below_is_not_clear() -> None:
    above = top_down([0.55, 0.0, TABLE_Z + 0.04])
    assert np.allclose(above[:3, 0], [0, 0, -1], atol=1e-9) and approach_tilt(above) < 1e-6
    assert clear_of_table(above, TABLE_Z)
    too_low = above.copy()
    too_low[2, 3] = TABLE_Z + 0.002
    assert not clear_of_table(too_low, TABLE_Z)
    raised = raised_clear_of_table(too_low, TABLE_Z)
    assert clear_of_table(raised, TABLE_Z) and np.allclose(raised[:3, :3], too_low[:3, :3]) and np.allclose(raised[:2, 3], too_low[:2, 3])
    from_below = above.copy()
    from_below[:3, :3] = np.diag([-1.0, 1.0, -1.0]) @ above[:3, :3]  # approach axis up: the pre-grasp is under the table
    from_below[2, 3] = TABLE_Z + 0.05
    assert not clear_of_table(from_below, TABLE_Z)
    assert np.array_equal(raised_clear_of_table(from_below, TABLE_Z), from_below)


def test_a_slightly_tilted_registration_is_stood_upright_about_the_model_centre() -> None:
    centre = np.array([0.01, -0.02, 0.03])
    tilted = np.eye(4)
    tilted[:3, :3] = Rotation.from_euler("zx", [0.7, math.radians(12)]).as_matrix()
    tilted[:3, 3] = [0.6, 0.1, 0.5]
    upright = upright_transform(tilted, centre)
    assert np.allclose(upright[:3, :3] @ [0, 0, 1], [0, 0, 1])
    assert math.isclose(math.atan2(upright[1, 0], upright[0, 0]), 0.7, abs_tol=0.02)
    assert np.allclose(upright[:3, :3] @ centre + upright[:3, 3], tilted[:3, :3] @ centre + tilted[:3, 3])
    on_its_side = tilted.copy()
    on_its_side[:3, :3] = Rotation.from_euler("x", math.radians(90)).as_matrix()
    assert np.array_equal(upright_transform(on_its_side, centre), on_its_side)  # another rest pose: kept


def test_an_upright_registration_a_centimetre_low_is_levelled_on_the_query_top() -> None:
    rng = np.random.default_rng(5)
    model = np.column_stack([rng.uniform(-0.03, 0.03, 300), rng.uniform(-0.03, 0.03, 300), np.full(300, 0.05)])
    low = np.eye(4)
    low[:3, :3] = Rotation.from_euler("z", 0.4).as_matrix()
    low[:3, 3] = [0.6, 0.1, 0.49 - 0.05]
    query = np.column_stack([rng.uniform(0.57, 0.63, 300), rng.uniform(0.07, 0.13, 300), np.full(300, 0.50)])
    levelled = level_with_query(low, model, query)
    assert math.isclose(levelled[2, 3], low[2, 3] + 0.01, abs_tol=1e-9)
    tipped = low.copy()
    tipped[:3, :3] = Rotation.from_euler("x", math.radians(20)).as_matrix()
    assert np.array_equal(level_with_query(tipped, model, query), tipped)
    query[:, 2] += 0.05
    assert np.array_equal(level_with_query(low, model, query), low)  # 6 cm apart: another face, kept


def test_a_bar_registered_upside_down_is_stood_upright_when_it_stands_as_high_as_the_query() -> None:
    rng = np.random.default_rng(13)
    bar = np.column_stack([rng.uniform(-0.06, 0.06, 500), rng.uniform(-0.01, 0.01, 500), rng.uniform(-0.01, 0.01, 500)])
    flipped = np.eye(4)
    flipped[:3, :3] = Rotation.from_euler("xz", [math.pi, 0.5]).as_matrix()
    flipped[:3, 3] = [0.6, 0.1, 0.51]
    query = bar @ flipped[:3, :3].T + flipped[:3, 3]
    stood = stood_upright_if_same_height(flipped, bar.mean(axis=0), bar, query)
    assert stood is not None and tilt_of(stood) < 1e-6
    assert math.isclose(math.atan2(stood[1, 0], stood[0, 0]), 0.5, abs_tol=0.02)
    standing = np.column_stack([query[:, :2], 0.51 + (query[:, 2] - 0.51) * 6])
    assert stood_upright_if_same_height(flipped, bar.mean(axis=0), bar, standing) is None


def test_a_grasp_a_centimetre_off_is_centred_between_the_fingers_and_along_the_pads() -> None:
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(0.54, 0.56, 400), rng.uniform(-0.04, 0.04, 400), np.full(400, TABLE_Z + 0.04)])
    off = top_down([0.55, 0.01, TABLE_Z + 0.04])  # fingers close along y, 1 cm off
    centred = centred_on_segment(off, points)
    assert abs(centred[1, 3]) < 0.003 and np.allclose(centred[[0, 2], 3], off[[0, 2], 3])
    assert np.array_equal(centred_on_segment(off, points[:5]), off)  # too few points: left as it is
    bar = np.column_stack([rng.uniform(0.50, 0.62, 600), rng.uniform(-0.01, 0.01, 600), np.full(600, TABLE_Z + 0.02)])
    past = top_down([0.58, 0.0, TABLE_Z + 0.02])  # 2 cm past the bar's middle, along the pads (tool z = x)
    along = centred_lengthwise(past, bar)
    assert abs(along[0, 3] - 0.56) < 0.003 and np.allclose(along[1:3, 3], past[1:3, 3])


def test_a_grasp_away_from_the_query_segment_is_off_its_footprint() -> None:
    points = np.array([[0.60, 0.10, TABLE_Z + 0.02], [0.66, 0.13, TABLE_Z + 0.03]])
    assert over_footprint(top_down([0.63, 0.11, TABLE_Z + 0.02]), points)
    assert over_footprint(top_down([0.675, 0.11, TABLE_Z + 0.02]), points)  # within 2 cm
    assert not over_footprint(top_down([0.63, 0.30, TABLE_Z + 0.02]), points)


def test_a_support_plane_is_a_table_height_or_four_coefficients_facing_the_object() -> None:
    assert np.allclose(parse_support_plane("0.7").normal, [0, 0, 1]) and parse_support_plane("0.7").offset == -0.7
    plane = parse_support_plane("0, 0, -2, 1.4", towards=np.array([[0.6, 0.0, 0.75]]))
    assert np.allclose(plane.normal, [0, 0, 1]) and math.isclose(plane.offset, -0.7)  # turned towards the object
    for bad in ("", "table", "1 2", "0 0 0 1", "nan"):
        with pytest.raises(ValueError, match="support_plane|plane"):
            parse_support_plane(bad)
    tilted = SupportPlane.from_coefficients([0.0, math.sin(0.3), math.cos(0.3), -0.5])
    level = levelling_transform(tilted)
    assert np.allclose(level[:3, :3] @ tilted.normal, [0, 0, 1])


def _bar_scene(rng: np.random.Generator, roll: float) -> tuple[np.ndarray, Registered]:
    """A 12 cm bar lying on the table at (0.6, 0.1), its model registered ``roll`` about its long axis,
    1 cm low and 1.5 cm along it; the crowd's grasp from above at the model's middle."""
    bar = np.column_stack([rng.uniform(-0.06, 0.06, 800), rng.uniform(-0.01, 0.01, 800), rng.uniform(-0.01, 0.01, 800)])
    truth = np.eye(4)
    truth[:3, 3] = [0.6, 0.1, TABLE_Z + 0.01]
    query = bar @ truth[:3, :3].T + truth[:3, 3]
    registration = truth.copy()
    registration[:3, :3] = Rotation.from_euler("x", roll).as_matrix()
    registration[:3, 3] += [0.015, 0.0, -0.01]
    grasp = Grasp(top_down([0.0, 0.0, 0.0], yaw=0.0), 3, 2, grasp_id="7", source_view="7")
    return query, Registered("12", "marker", bar, [grasp], registration, 0.1)


def test_the_plan_stands_a_rolled_bar_up_centres_its_grasp_and_says_what_it_did() -> None:
    query, registered = _bar_scene(np.random.default_rng(17), math.pi)
    plan = plan_grasps(query, [registered], SupportPlane.at_height(TABLE_Z))
    kept = plan.kept
    assert kept and plan.skipped == []
    best = kept[0]
    assert best.rest_pose["stood_up"] and "stood up" in best.corrections
    pose = best.grasp.pose
    assert approach_tilt(pose) < math.radians(1)  # from above again, not from below
    assert np.linalg.norm(pose[:2, 3] - [0.6, 0.1]) < 0.004  # back on the bar's middle
    assert pose[2, 3] >= TABLE_Z + PR2_GRIPPER.finger_clearance_m - 1e-9
    answer = best.to_dict()
    assert answer["model_id"] == 12 and answer["grasp_id"] == "7" and (answer["attempts"], answer["successes"]) == (3, 2)
    assert np.allclose(answer["pregrasp"]["position"], np.asarray(answer["position"]) + [0, 0, PR2_GRIPPER.pregrasp_backoff_m])
    assert np.allclose(answer["approach"], [0, 0, -1], atol=1e-6) and answer["opening_m"] == PR2_GRIPPER.max_opening_m
    # the rolled registration's own grasp (from below) is in the debug, dropped, and why
    dropped = [g for g in plan.grasps if not g.kept]
    assert dropped and "support plane" in dropped[0].why


def test_without_a_support_plane_the_plan_says_which_corrections_it_skipped() -> None:
    query, registered = _bar_scene(np.random.default_rng(19), 0.0)
    plan = plan_grasps(query, [registered], None)
    assert plan.skipped and any("support plane" in s for s in plan.skipped)
    assert plan.kept and plan.debug()["support_plane"] is None and "assumed" in plan.debug()["up"]


def test_the_plan_works_in_a_frame_whose_up_is_not_z() -> None:
    """The same scene turned 90° about x (up is -y in the cloud's frame): the same grasp, turned."""
    query, registered = _bar_scene(np.random.default_rng(23), 0.0)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("x", math.pi / 2).as_matrix()
    level = plan_grasps(query, [registered], SupportPlane.at_height(TABLE_Z)).kept[0].grasp.pose
    turned_query = query @ turn[:3, :3].T
    turned = Registered(registered.model_id, registered.label, registered.model_points, registered.grasps,
                        turn @ registered.model_to_query, registered.s_err)
    plane = SupportPlane.from_coefficients(list(turn[:3, :3] @ [0, 0, 1]) + [-TABLE_Z], towards=turned_query)
    planned = plan_grasps(turned_query, [turned], plane).kept[0].grasp.pose
    assert np.allclose(planned, turn @ level, atol=1e-6)


def test_a_failed_registration_s_grasps_are_dropped_off_the_footprint_and_the_best_tried_come_first() -> None:
    query, registered = _bar_scene(np.random.default_rng(29), 0.0)
    far = registered.model_to_query.copy()
    far[1, 3] += 0.3  # a registration 30 cm off the bar
    tried = Grasp(top_down([0.0, 0.0, 0.0]), 4, 4, grasp_id="8")  # held four times in four: ranks first
    lost = Registered("13", "marker", registered.model_points, [registered.grasps[0], tried], far, 0.4)
    plan = plan_grasps(query, [registered, lost], SupportPlane.at_height(TABLE_Z))
    assert [g.grasp.grasp_id for g in plan.kept] == ["7"]
    dropped = [g for g in plan.grasps if not g.kept]
    assert [g.grasp.grasp_id for g in dropped] == ["8", "7"]  # the model's own order: 4/4 before 2/3
    assert all("footprint" in g.why for g in dropped)
