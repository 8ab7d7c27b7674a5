"""Grasp outcomes come from the robot that executed the grasp (its robot token), or from the study's
staff as a correction; another robot, or another researcher, finds no such model."""

from __future__ import annotations

import numpy as np

from backend.models import ObjectModelRow
from tests.backend.conftest import Api, make_robot, make_world, staff
from worker.perception.grasps import Grasp


def _model(api: Api, study_id: int | None) -> int:
    grasps = [Grasp(np.eye(4), 1, 1, grasp_id=view, source_view=view).to_dict() for view in ("7", "8")]
    with api.session() as db:
        row = ObjectModelRow(study_id=study_id, label="soap", blob_sha256="0" * 64, points=10, views=[], grasps=grasps)
        db.add(row)
        db.commit()
        return row.id


def _stats(answer: object) -> list[tuple[str, int, int]]:
    return [(g["grasp_id"], g["attempts"], g["successes"]) for g in answer.json()["grasps"]]  # type: ignore[attr-defined]


def test_the_robot_reports_what_it_executed(api: Api) -> None:
    w = make_world(api)  # the study's condition runs on w.robot
    model = _model(api, w.study["id"])
    held = api.post(f"/models/{model}/grasp-outcomes", w.robot["token"], json={"grasp_id": "8", "success": True})
    assert held.status_code == 200, held.text
    assert _stats(held) == [("7", 1, 1), ("8", 2, 2)]
    corrected = api.post(f"/models/{model}/grasp-outcomes", w.researcher, json={"grasp_id": "7", "success": False})
    assert corrected.status_code == 200 and _stats(corrected) == [("7", 2, 1), ("8", 2, 2)]

    # a robot that runs none of the study's conditions, and another study's researcher: no such model
    stranger_robot = make_robot(api, w.admin, name="pr2-elsewhere")
    for token in (stranger_robot["token"], staff(api, "researcher")):
        refused = api.post(f"/models/{model}/grasp-outcomes", token, json={})  # refused before the body is read
        assert refused.status_code == 404 and refused.json()["detail"] == f"model {model} not found", refused.text
    # a model of no study is every robot's to report on
    shared = _model(api, None)
    assert api.post(f"/models/{shared}/grasp-outcomes", stranger_robot["token"],
                    json={"grasp_id": "7", "success": True}).status_code == 200
