"""``crowdgrasp study simulate`` end to end, short: two bot participants share two simulated robots
(``crowdgrasp serve --robots 2``) for a minute, then the loop is closed. The rows it leaves in the
platform's database are checked against what the bots did and against the printed report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, text

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, str]:
    data_dir = tmp_path_factory.mktemp("study")
    report_file = data_dir / "report.json"
    run = subprocess.run(
        [sys.executable, "-m", "crowdgrasp.cli", "study", "simulate", "--participants", "2", "--minutes", "1",
         "--robots", "2", "--seed", "4", "--data-dir", str(data_dir / "platform"), "--json", str(report_file)],
        cwd=ROOT, capture_output=True, text=True, timeout=540)
    serve_log = data_dir / "platform" / "serve.log"
    assert run.returncode == 0, f"{run.stderr[-3000:]}\nserve.log: {serve_log.read_text()[-3000:] if serve_log.exists() else ''}"
    return json.loads(report_file.read_text()), data_dir / "platform", run.stdout


def rows(data_dir: Path, query: str, **params: object) -> list[Any]:
    engine = create_engine(f"sqlite:///{data_dir / 'crowdgrasp.db'}")
    try:
        with engine.connect() as connection:
            return list(connection.execute(text(query), params))
    finally:
        engine.dispose()


def test_serve_started_two_robots_each_with_its_own_bridge(simulated: tuple[dict[str, Any], Path, str]) -> None:
    report, data_dir, _ = simulated
    robots = rows(data_dir, "SELECT id, name, kind, bridge_url FROM robots ORDER BY id")
    assert [(r.name, r.kind) for r in robots] == [("sim-pr2", "sim"), ("sim-pr2-2", "sim")]
    ports = [int(r.bridge_url.rsplit(":", 1)[1]) for r in robots]
    assert ports[1] == ports[0] + 1
    assert report["simulation"]["robots"] == [r.id for r in robots]
    assert not list(data_dir.glob("bridge-spool*/rejected/*")), "a bridge's record was refused by the backend"


def test_sessions_and_grasp_records_are_what_the_bots_did(simulated: tuple[dict[str, Any], Path, str]) -> None:
    report, data_dir, _ = simulated
    study_id, bots = report["study_id"], report["simulation"]["bots"]
    assert all(bot["error"] is None for bot in bots), bots
    sessions = rows(data_dir, "SELECT id, robot_id, user_id, status FROM sessions WHERE study_id = :s", s=study_id)
    assert sorted(s.id for s in sessions) == sorted(bot["session_id"] for bot in bots)
    assert {b["route"] for b in bots} == {"slot", "queue"}  # one booked, one queued on the fly
    assert len({s.robot_id for s in sessions}) == 2  # both robots in use at once (parallel sessions)
    assert report["participants"] == len({s.user_id for s in sessions}) == 2
    assert report["sessions"]["total"] == len(sessions)

    grasps = rows(data_dir, "SELECT idempotency_key, raw_label, object_id, success, placement_hit FROM grasps "
                            "WHERE study_id = :s", s=study_id)
    captured = sum(bot["captured"] for bot in bots)
    # the robot records every pickup it saw; a bot that gave up waiting for a capture event that came
    # late counts a failed try, and that record stays unlabelled, as a person's would
    assert captured >= 1 and len(grasps) >= captured and len(grasps) == report["grasps"]["total"]
    unseen = len(grasps) - captured
    assert unseen <= 2, f"{unseen} records no bot knew of"
    # every record carries the label its bot typed, noise and all (an empty one: no label)
    typed = {label["grasp_id"]: label["text"].strip() or None for bot in bots for label in bot["labels"]}
    by_key = {g.idempotency_key: g.raw_label for g in grasps}
    assert {key: by_key.get(key, "missing") for key in typed} == typed
    assert all(label is None for key, label in by_key.items() if key not in typed)
    hits = sum(bool(g.placement_hit) for g in grasps)
    assert report["grasps"]["placement_hits"] == hits
    # a bot counts the hits whose 'placed' event it heard before moving on; the robot records every one
    assert sum(bot["placement_hits"] for bot in bots) <= hits <= sum(bot["placements"] for bot in bots) + unseen
    assert report["grasps"]["success_rate"] == pytest.approx(sum(g.success for g in grasps) / len(grasps))
    labelled = [g for g in grasps if g.raw_label]
    assert report["labels"]["labelled_records"] == len(labelled)
    assert report["labels"]["distinct_raw_labels"] == len({g.raw_label for g in labelled})


def test_curation_models_and_the_report_close_the_loop(simulated: tuple[dict[str, Any], Path, str]) -> None:
    report, data_dir, printed = simulated
    study_id, steps = report["study_id"], report["simulation"]["steps"]
    grasps = rows(data_dir, "SELECT raw_label, object_id FROM grasps WHERE study_id = :s", s=study_id)
    labelled = [g for g in grasps if g.raw_label]
    # curation put every labelled record onto a canonical object
    assert labelled and all(g.object_id is not None for g in labelled)
    assert report["labels"]["objects"] == len({g.object_id for g in labelled})
    assert steps["curation"]["labels"] == len({g.raw_label for g in labelled})
    # the model build succeeded and made the models the report counts
    job = rows(data_dir, "SELECT kind, status FROM jobs WHERE id = :j", j=steps["model_build_job"])[0]
    assert job.status == "succeeded"
    models = rows(data_dir, "SELECT object_id, label FROM object_models WHERE study_id = :s AND active", s=study_id)
    assert len(models) >= 1 and report["models"] == len(models)
    assert sum(o["models"] for o in report["objects"]) == sum(m.object_id is not None for m in models)
    assert {o["object_id"]: o["records"] for o in report["objects"]} == {
        oid: sum(g.object_id == oid for g in labelled) for oid in {g.object_id for g in labelled}}
    assert report["models_per_object"] == pytest.approx(len(models) / len({m.label for m in models}))
    # the printed report says the same
    assert f"participants          {report['participants']}" in printed
    assert f"grasps                {report['grasps']['total']}" in printed
    assert "label agreement       before curation" in printed
