"""Recognise, then grasp (``crowdgrasp grasp-eval``, ``bench/grasp_eval/``): executed grasps' outcomes feed the ranking, and a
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
from bench.grasp_eval.cli import grasp_eval_command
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


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_short_grasp_eval_lifts_the_recognised_object_and_learns(tmp_path: Path) -> None:
    """One object, three crowd picks, two placements: the whole loop through the CLI."""
    out = tmp_path / "grasp-eval.json"
    result = CliRunner().invoke(
        grasp_eval_command,
        ["--objects", "1", "--trials", "2", "--crowd-picks", "3", "--seed", "0", "--json", str(out), "--keep", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert set(report) >= {"success_rate", "per_object", "baselines", "trials"}
    assert report["grasps_from"] == "POST /api/v1/recognitions"  # the grasps a REST client gets
    assert report["recognition_timing"]["worker_p50_ms"] > 0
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


def test_failures_are_counted_per_reason_for_one_method() -> None:
    from bench.grasp_eval.report import failure_counts
    from bench.grasp_eval.rig import APPROACH_FAILED, Outcome, Placement
    from bench.grasp_eval.trials import TrialResult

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
    from bench.grasp_eval.rig import widest_section_height

    rng = np.random.default_rng(7)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = np.array([0.6, 0.1, 0.58])
    sphere = centre + 0.028 * directions
    closing, along = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    assert abs(widest_section_height(sphere, closing, along, centre[:2]) - centre[2]) < 0.004
    corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.013, 0.013) for z in (0.55, 0.57)])
    assert abs(widest_section_height(corners, closing, along, np.zeros(2)) - 0.56) < 1e-9


def test_the_report_splits_the_trials_by_whether_the_crowd_saw_the_rest_pose() -> None:
    from bench.grasp_eval.config import GraspEvalConfig
    from bench.grasp_eval.report import report
    from bench.grasp_eval.rig import Outcome, Placement
    from bench.grasp_eval.trials import TrialResult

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

    from bench.grasp_eval.crowd import footprint_yaw, participant_pick
    from bench.grasp_eval.rig import Placement, rig_for
    from robot_bridge.config import default_objects_dir
    from robot_bridge.sim.scene import TABLE_TOP_Z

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




def test_no_production_module_imports_the_benchmarks() -> None:
    """bench/ drives the product from outside: backend, worker, robot_bridge and crowdgrasp never import
    it (the CLI names ``grasp-eval``'s module as a string, imported on use)."""
    import ast

    root = Path(__file__).resolve().parents[2]
    importers = []
    for package in ("backend", "worker", "robot_bridge", "crowdgrasp"):
        for path in (root / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(n == "bench" or n.startswith("bench.") for n in names):
                    importers.append(str(path.relative_to(root)))
    assert importers == []


def test_grasp_eval_against_a_running_platform_needs_its_robot_token_and_a_login(monkeypatch: pytest.MonkeyPatch,
                                                                                 tmp_path: Path) -> None:
    for name in ("CROWDGRASP_ROBOT_TOKEN", "CROWDGRASP_EMAIL", "CROWDGRASP_PASSWORD"):
        monkeypatch.delenv(name, raising=False)
    result = CliRunner().invoke(grasp_eval_command, ["--objects", "1", "--trials", "1", "--api", "http://127.0.0.1:9"])
    assert result.exit_code == 2 and "CROWDGRASP_ROBOT_TOKEN" in result.output
    kept = CliRunner().invoke(grasp_eval_command, ["--api", "http://127.0.0.1:9", "--keep", str(tmp_path)])
    assert kept.exit_code == 2 and "cannot go with --keep" in kept.output
