"""Recognise, then grasp (``crowdgrasp grasp-eval``): executed grasps' outcomes feed the ranking, and a
short run of the whole loop on the simulated PR2 (scripted crowd, import, build, trials, baselines)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from backend.core.config import Settings
from backend.core.db import session_scope
from backend.core.migrate import upgrade
from backend.models import ObjectModelRow
from backend.services.errors import ServiceError
from backend.services.object_models import record_grasp_outcome
from worker.perception.grasps import Grasp, rank_grasps, with_statistics


def _model_row(settings: Settings) -> int:
    upgrade(settings.sqlalchemy_url)
    grasps = [Grasp(np.eye(4), 1, 1, grasp_id=view, source_view=view).to_dict() for view in ("7", "8")]
    with session_scope(settings.sqlalchemy_url) as db:
        row = ObjectModelRow(label="soap", blob_sha256="0" * 64, points=10, views=[], grasps=grasps, active=True)
        db.add(row)
        db.flush()
        return row.id


def test_a_failed_grasp_ranks_below_one_that_held(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    model_id = _model_row(settings)
    with session_scope(settings.sqlalchemy_url) as db:
        updated = record_grasp_outcome(db, model_id, "7", success=False)
        record_grasp_outcome(db, model_id, "8", success=True)
    assert (updated["attempts"], updated["successes"]) == (2, 1)
    with session_scope(settings.sqlalchemy_url) as db:
        stored = db.get(ObjectModelRow, model_id)
        assert stored is not None
        statistics = stored.grasps
    assert [(g["grasp_id"], g["attempts"], g["successes"]) for g in statistics] == [("7", 2, 1), ("8", 2, 2)]
    built = [Grasp(np.eye(4), 1, 1, grasp_id="7"), Grasp(np.eye(4), 1, 1, grasp_id="8"), Grasp(np.eye(4), 1, 1)]
    ranked = rank_grasps(with_statistics(built, statistics))
    # "8" held twice in two; "7" failed once; a grasp without a recorded outcome keeps its build figures
    assert [g.grasp_id for g in ranked] == ["8", None, "7"]


def test_an_outcome_for_a_grasp_the_model_lacks_is_refused_by_name(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    model_id = _model_row(settings)
    with session_scope(settings.sqlalchemy_url) as db:
        with pytest.raises(ServiceError, match=r"model \d+ has no grasp '99' \(its grasps: 7, 8\)") as missing_grasp:
            record_grasp_outcome(db, model_id, "99", success=True)
        with pytest.raises(ServiceError, match="model 12345 not found") as missing_model:
            record_grasp_outcome(db, 12345, "7", success=True)
    assert missing_grasp.value.status_code == missing_model.value.status_code == 404


def test_grasps_that_would_put_the_fingers_into_the_table_are_not_candidates() -> None:
    from worker.grasp_eval import TABLE_Z_IN_BASE, centroid_grasp, clear_of_table, raised_clear_of_table

    above = centroid_grasp(np.array([0.55, 0.0, TABLE_Z_IN_BASE + 0.04]))
    assert np.allclose(above[:3, 0], [0, 0, -1], atol=1e-9)  # the tool's approach axis points down
    assert clear_of_table(above)
    too_low = above.copy()
    too_low[2, 3] = TABLE_Z_IN_BASE + 0.002
    assert not clear_of_table(too_low)
    raised = raised_clear_of_table(too_low)  # from above: raised until the fingers clear the table
    assert clear_of_table(raised) and np.allclose(raised[:3, :3], too_low[:3, :3]) and np.allclose(raised[:2, 3], too_low[:2, 3])
    from_below = above.copy()
    from_below[:3, :3] = np.diag([-1.0, 1.0, -1.0]) @ above[:3, :3]  # approach axis up: its pre-grasp is under the table
    from_below[2, 3] = TABLE_Z_IN_BASE + 0.05
    assert not clear_of_table(from_below)
    assert np.array_equal(raised_clear_of_table(from_below), from_below)  # not a grasp from above: left alone


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_short_grasp_eval_lifts_the_recognised_object_and_learns(tmp_path: Path) -> None:
    """One object, three crowd picks, two placements: the whole loop through the CLI."""
    out = tmp_path / "grasp-eval.json"
    result = CliRunner().invoke(
        __import__("worker.grasp_eval", fromlist=["grasp_eval_command"]).grasp_eval_command,
        ["--objects", "1", "--trials", "2", "--crowd-picks", "3", "--seed", "0", "--json", str(out), "--keep", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert set(report) >= {"success_rate", "per_object", "baselines", "trials"}
    assert report["trials"] == 2
    assert report["crowd"]["soap"]["records"] >= 1
    assert report["per_object"]["soap"]["trials"] == 2
    assert set(report["baselines"]) == {"centroid_top_down", "raw_record"}
    assert report["success_rate"] >= 0.5
    assert report["success_rate"] >= report["baselines"]["raw_record"]
    assert "overall" in result.output
    # every executed recognised grasp went back into its model's statistics
    settings = Settings(data_dir=tmp_path / "run" / "data")
    with session_scope(settings.sqlalchemy_url) as db:
        rows = db.query(ObjectModelRow).filter(ObjectModelRow.active.is_(True)).all()
        attempts = sum(int(g["attempts"]) for row in rows for g in row.grasps)
        records = sum(len(row.grasps) for row in rows)
    assert report["outcomes_fed_back"] >= 1
    assert attempts == records + report["outcomes_fed_back"]


def test_the_api_records_an_outcome_and_the_model_shows_it(tmp_path: Path) -> None:
    """``POST /api/v1/models/{id}/grasp-outcomes``: what a robot's operator (or grasp-eval) reports."""
    from fastapi.testclient import TestClient

    from backend.main import create_app
    from backend.models import Role
    from backend.services import accounts

    settings = Settings(data_dir=tmp_path, frontend_dist=tmp_path / "no-frontend")
    model_id = _model_row(settings)
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as client:
        with app.state.sessionmaker() as db:
            accounts.create_user(db, "researcher@example.org", "staff-password", Role.researcher)
            db.commit()
        login = client.post("/api/v1/auth/login", json={"email": "researcher@example.org", "password": "staff-password"})
        client.cookies.clear()
        headers = {"Authorization": f"Bearer {login.json()['access_token']}"}
        response = client.post(f"/api/v1/models/{model_id}/grasp-outcomes", headers=headers,
                               json={"grasp_id": "8", "success": False})
        assert response.status_code == 200, response.text
        model = response.json()
        assert [(g["grasp_id"], g["attempts"], g["successes"]) for g in model["grasps"]] == [("7", 1, 1), ("8", 2, 1)]
        assert model["grasp_stats"]["best_index"] == 0
        missing = client.post(f"/api/v1/models/{model_id}/grasp-outcomes", headers=headers,
                              json={"grasp_id": "99", "success": True})
        assert missing.status_code == 404 and "has no grasp '99'" in missing.text
        anonymous = client.post(f"/api/v1/models/{model_id}/grasp-outcomes", json={"grasp_id": "7", "success": True})
        assert anonymous.status_code == 401


def test_a_slightly_tilted_registration_is_stood_upright_about_the_model_centre() -> None:
    import math

    from scipy.spatial.transform import Rotation

    from worker.grasp_eval import upright_transform

    centre = np.array([0.01, -0.02, 0.03])
    tilted = np.eye(4)
    tilted[:3, :3] = Rotation.from_euler("zx", [0.7, math.radians(12)]).as_matrix()
    tilted[:3, 3] = [0.6, 0.1, 0.5]
    upright = upright_transform(tilted, centre)
    assert np.allclose(upright[:3, :3] @ [0, 0, 1], [0, 0, 1])
    assert math.isclose(math.atan2(upright[1, 0], upright[0, 0]), 0.7, abs_tol=0.02)
    # the model's centre lands where the registration put it
    assert np.allclose(upright[:3, :3] @ centre + upright[:3, 3], tilted[:3, :3] @ centre + tilted[:3, 3])
    on_its_side = tilted.copy()
    on_its_side[:3, :3] = Rotation.from_euler("x", math.radians(90)).as_matrix()
    assert np.array_equal(upright_transform(on_its_side, centre), on_its_side)  # another rest pose: kept


def test_a_grasp_a_centimetre_off_is_centred_between_the_fingers_on_the_query_points() -> None:
    from worker.grasp_eval import TABLE_Z_IN_BASE, centred_on_segment, centroid_grasp

    rng = np.random.default_rng(3)
    # an 8 cm wide object's visible points around x = 0.55, y = 0.0 (its top, 4 cm above the table)
    points = np.column_stack([rng.uniform(0.54, 0.56, 400), rng.uniform(-0.04, 0.04, 400),
                              np.full(400, TABLE_Z_IN_BASE + 0.04)])
    off = centroid_grasp(np.array([0.55, 0.01, TABLE_Z_IN_BASE + 0.04]))  # fingers close along y, 1 cm off
    centred = centred_on_segment(off, points)
    # one step centres on the points inside the open gap (the 4.5 cm each side clips the far edge)
    assert abs(centred[1, 3]) < 0.003 and np.allclose(centred[[0, 2], 3], off[[0, 2], 3])
    assert np.array_equal(centred_on_segment(off, points[:5]), off)  # too few points: left as it is
    far = np.column_stack([points[:, 0], points[:, 1] + 0.075, points[:, 2]])  # the points are not the grasped part
    assert np.array_equal(centred_on_segment(off, far), off)


def test_an_upright_registration_a_centimetre_low_is_levelled_on_the_query_top() -> None:
    import math

    from scipy.spatial.transform import Rotation

    from worker.grasp_eval import level_with_query

    rng = np.random.default_rng(5)
    # a model's top face 5 cm above its frame's origin, and the query's top 4 cm above the table
    model = np.column_stack([rng.uniform(-0.03, 0.03, 300), rng.uniform(-0.03, 0.03, 300), np.full(300, 0.05)])
    low = np.eye(4)
    low[:3, :3] = Rotation.from_euler("z", 0.4).as_matrix()
    low[:3, 3] = [0.6, 0.1, 0.49 - 0.05]  # puts the model's top at 0.49: a centimetre under the query's
    query = np.column_stack([rng.uniform(0.57, 0.63, 300), rng.uniform(0.07, 0.13, 300), np.full(300, 0.50)])
    levelled = level_with_query(low, model, query)
    assert math.isclose(levelled[2, 3], low[2, 3] + 0.01, abs_tol=1e-9)
    assert np.array_equal(levelled[:3, :3], low[:3, :3]) and np.array_equal(levelled[:2, 3], low[:2, 3])
    tipped = low.copy()
    tipped[:3, :3] = Rotation.from_euler("x", math.radians(20)).as_matrix()
    assert np.array_equal(level_with_query(tipped, model, query), tipped)  # not upright: as registered
    query[:, 2] += 0.05
    assert np.array_equal(level_with_query(low, model, query), low)  # 6 cm apart: another face, kept


def test_failures_are_counted_per_reason_for_one_method() -> None:
    from worker.grasp_eval import APPROACH_FAILED, Outcome, Placement, TrialResult, failure_counts

    where = Placement(0, 0.0, 0.6, 0.0)
    trials = [TrialResult("soap", where, "soap", {"recognised": Outcome(True, "lifted and held", 0.15),
                                                  "centroid_top_down": Outcome(False, "dropped")}),
              TrialResult("soap", where, "soap", {"recognised": Outcome(False, APPROACH_FAILED),
                                                  "centroid_top_down": Outcome(False, "dropped")}),
              TrialResult("soap", where, "unknown", {"recognised": Outcome(False, "recognised as unknown")})]
    assert failure_counts(trials, "recognised") == {APPROACH_FAILED: 1, "recognised as unknown": 1}
    assert failure_counts(trials, "centroid_top_down") == {"dropped": 2}
    assert failure_counts(trials, "raw_record") == {}


def test_the_pads_first_touch_a_round_fruit_at_its_equator_and_a_box_at_mid_height() -> None:
    from worker.grasp_eval import widest_section_height

    rng = np.random.default_rng(7)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = np.array([0.6, 0.1, 0.58])
    sphere = centre + 0.028 * directions
    closing, along = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    assert abs(widest_section_height(sphere, closing, along, centre[:2]) - centre[2]) < 0.004
    corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.013, 0.013) for z in (0.55, 0.57)])
    assert abs(widest_section_height(corners, closing, along, np.zeros(2)) - 0.56) < 1e-9


def test_a_grasp_off_the_middle_of_a_bar_slides_along_the_pads_to_it() -> None:
    from worker.grasp_eval import TABLE_Z_IN_BASE, centred_lengthwise, centroid_grasp

    rng = np.random.default_rng(11)
    # a 12 cm bar lying along x (the pads' faces, tool z, for a yaw-0 grasp from above), 2 cm wide
    points = np.column_stack([rng.uniform(0.50, 0.62, 600), rng.uniform(-0.01, 0.01, 600),
                              np.full(600, TABLE_Z_IN_BASE + 0.02)])
    off = centroid_grasp(np.array([0.58, 0.0, TABLE_Z_IN_BASE + 0.02]))  # 2 cm past the bar's middle
    assert np.allclose(np.abs(off[:3, 2]), [1, 0, 0], atol=1e-9)
    centred = centred_lengthwise(off, points)
    assert abs(centred[0, 3] - 0.56) < 0.003 and np.allclose(centred[1:3, 3], off[1:3, 3])
    far = off.copy()
    far[0, 3] = 0.61  # 5 cm off: the points are not the part the grasp was for
    assert np.array_equal(centred_lengthwise(far, points), far)
    from_the_side = off.copy()
    from_the_side[:3, :3] = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])  # approach along +x
    assert np.array_equal(centred_lengthwise(from_the_side, points), from_the_side)


def test_the_report_splits_the_trials_by_whether_the_crowd_saw_the_rest_pose() -> None:
    from worker.grasp_eval import GraspEvalConfig, Outcome, Placement, TrialResult, report

    held, dropped = Outcome(True, "lifted and held", 0.15), Outcome(False, "dropped")

    def trial(rest: int, success: bool, covered: bool) -> TrialResult:
        outcome = held if success else dropped
        return TrialResult("correction_fluid", Placement(rest, 0.0, 0.6, 0.0), "correction_fluid",
                           {"recognised": outcome, "centroid_top_down": dropped, "raw_record": dropped},
                           pose_has_records=covered)

    trials = [trial(0, True, True), trial(0, True, True), trial(2, False, False), trial(1, True, True)]
    crowd = {"correction_fluid": {"attempts": 6, "records": 4, "records_per_rest_pose": [2, 2, 0]}}
    result = report(trials, crowd, {"models": 2}, GraspEvalConfig(objects=1, trials=4), seconds=1.0, crowd_seconds=0.5)
    assert result["success_rate"] == 0.75 and result["trials"] == 4  # over every trial, uncovered ones too
    coverage = result["by_rest_pose_coverage"]
    assert (coverage["poses_with_records"]["trials"], coverage["poses_with_records"]["success_rate"]) == (3, 1.0)
    assert (coverage["poses_without_records"]["trials"], coverage["poses_without_records"]["success_rate"]) == (1, 0.0)
    row = result["per_object"]["correction_fluid"]
    assert (row["trials_in_poses_with_records"], row["successes_in_poses_with_records"]) == (3, 3)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_scripted_participant_picks_a_thin_bottle_lying_flat_at_any_yaw() -> None:
    """The correction fluid (2.7 x 11 x 2 cm) in the sim: the mesh is posed where pybullet has it (its
    base pose is the inertial frame, turned from the mesh's axes), the fingers close across its narrow
    side, and the pads, lowered past its widest section, lift it. It lies only flat: stood on its
    2 cm edge it tips over (tests/bridge/test_sim_rest_poses.py)."""
    import math

    from robot_bridge.config import default_objects_dir
    from robot_bridge.sim.scene import TABLE_TOP_Z
    from worker.grasp_eval import Placement, footprint_yaw, participant_pick, rig_for

    with rig_for(default_objects_dir() / "correction_fluid", 0) as rig:
        assert rig.rest_poses == 1
        rig.place(Placement(0, 0.4, 0.58, -0.15))
        vertices = rig.mesh_in_world()
        # lying flat on the table, 11 cm along the yaw it was laid at, 2.7 cm across, 2 cm high
        along, across = np.array([math.cos(0.4), math.sin(0.4)]), np.array([-math.sin(0.4), math.cos(0.4)])
        assert abs(vertices[:, 2].min() - TABLE_TOP_Z) < 0.003
        assert np.allclose([np.ptp(vertices[:, :2] @ along), np.ptp(vertices[:, :2] @ across), np.ptp(vertices[:, 2])],
                           [0.110, 0.027, 0.020], atol=0.004)
        assert abs(math.sin(footprint_yaw(vertices) - 0.4)) < 0.1
        for rest, yaw, y in ((0, 0.4, -0.15), (0, 2.0, 0.15)):
            record = participant_pick(rig, Placement(rest, yaw, 0.58, y))
            assert record is not None, f"rest pose {rest} not picked"
            assert record.rest == rest and record.gripper_pose["frame"] == "base_link"


def test_a_bar_registered_upside_down_is_stood_upright_when_it_stands_as_high_as_the_query() -> None:
    import math

    from scipy.spatial.transform import Rotation

    from worker.grasp_eval import registration_tilt, stood_upright_if_same_height

    rng = np.random.default_rng(13)
    # a 12 cm bar, 2 cm thick, lying along its model frame's x axis (a lying marker's model)
    bar = np.column_stack([rng.uniform(-0.06, 0.06, 500), rng.uniform(-0.01, 0.01, 500), rng.uniform(-0.01, 0.01, 500)])
    flipped = np.eye(4)  # rolled 180 degrees about its long axis, laid at yaw 0.5: a cylinder fits either way
    flipped[:3, :3] = Rotation.from_euler("xz", [math.pi, 0.5]).as_matrix()
    flipped[:3, 3] = [0.6, 0.1, 0.51]
    query = bar @ flipped[:3, :3].T + flipped[:3, 3]
    stood = stood_upright_if_same_height(flipped, bar.mean(axis=0), bar, query)
    assert stood is not None and registration_tilt(stood) < 1e-6
    assert math.isclose(math.atan2(stood[1, 0], stood[0, 0]), 0.5, abs_tol=0.02)  # the bar's long axis kept
    standing = np.column_stack([query[:, :2], 0.51 + (query[:, 2] - 0.51) * 6])  # the query 12 cm tall: another pose
    assert stood_upright_if_same_height(flipped, bar.mean(axis=0), bar, standing) is None


def test_a_grasp_away_from_the_query_segment_is_not_a_candidate() -> None:
    from worker.grasp_eval import TABLE_Z_IN_BASE, centroid_grasp, over_footprint

    points = np.array([[0.60, 0.10, TABLE_Z_IN_BASE + 0.02], [0.66, 0.13, TABLE_Z_IN_BASE + 0.03]])
    assert over_footprint(centroid_grasp(np.array([0.63, 0.11, TABLE_Z_IN_BASE + 0.02])), points)
    assert over_footprint(centroid_grasp(np.array([0.675, 0.11, TABLE_Z_IN_BASE + 0.02])), points)  # within 2 cm
    assert not over_footprint(centroid_grasp(np.array([0.63, 0.30, TABLE_Z_IN_BASE + 0.02])), points)  # 17 cm off
