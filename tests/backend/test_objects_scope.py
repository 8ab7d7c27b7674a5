"""Canonical objects are one study's (issue 19's findings, replayed): a researcher of another study can
neither rename them nor pull their records onto an object of theirs, participants read no crowd labels,
and a record maps only onto its own study's objects."""

from __future__ import annotations

from tests.backend.conftest import Api, make_condition, make_study, register, staff
from tests.backend.test_grasps import live_world, metadata, small_cloud, upload
from worker.perception.io import pcd_bytes as write_pcd


def _labelled(api: Api, robot_token: str, label: str, count: int) -> list[int]:
    return [upload(api, robot_token, write_pcd(small_cloud(seed=i)), metadata(raw_label=label)).json()["id"]
            for i in range(count)]


def test_another_researcher_can_neither_rename_nor_pull_records(api: Api) -> None:
    a, participant, _ = live_world(api)
    tins = _labelled(api, a.robot["token"], "cookie_tin", 3)
    apple = api.post("/objects", a.researcher, json={"name": "green apple", "study_id": a.study["id"]})
    assert apple.status_code == 201, apple.text
    b = staff(api, "researcher")
    b_study = make_study(api, b, name="B's study")

    # B renames A's object: as if it did not exist, and nothing changed
    renamed = api.put(f"/objects/{apple.json()['id']}", b, json={"name": "renamed by rival"})
    assert renamed.status_code == 404 and renamed.json()["detail"] == f"object {apple.json()['id']} not found"
    assert api.put(f"/objects/{apple.json()['id']}", b, json={}).status_code == 404  # before the body is read
    assert api.delete(f"/objects/{apple.json()['id']}", b).status_code == 404
    assert api.get(f"/objects/{apple.json()['id']}", a.researcher).json()["name"] == "green apple"
    assert [w["name"] for w in api.get(f"/studies/{a.study['id']}/wanted", participant).json()] == ["green apple"]

    # B's object with A's crowd label maps none of A's records; B cannot make one in A's study either
    mine = api.post("/objects", b, json={"name": "tin", "aliases": ["cookie_tin"], "study_id": b_study["id"]})
    assert mine.status_code == 201, mine.text
    assert all(api.get(f"/grasps/{g}", a.researcher).json()["object_id"] is None for g in tins)
    intrude = api.post("/objects", b, json={"name": "tin", "aliases": ["cookie_tin"], "study_id": a.study["id"]})
    assert intrude.status_code == 404 and intrude.json()["detail"] == f"study {a.study['id']} not found"
    assert api.post("/objects", b, json={"name": "global tin"}).status_code == 403  # no study: admins only

    # A's own object with that alias maps A's three records, and only onto A's object
    theirs = api.post("/objects", a.researcher, json={"name": "cookie tin", "aliases": ["cookie_tin"],
                                                      "study_id": a.study["id"]}).json()
    assert {api.get(f"/grasps/{g}", a.researcher).json()["object_id"] for g in tins} == {theirs["id"]}
    # and B cannot point one of A's records at B's object
    assert api.patch(f"/grasps/{tins[0]}", a.researcher, json={"object_id": mine.json()["id"]}).status_code == 404

    # listings: each researcher sees their own study's objects only
    assert {o["name"] for o in api.get("/objects", b).json()} == {"tin"}
    assert {o["name"] for o in api.get("/objects", a.researcher).json()} == {"green apple", "cookie tin"}
    assert api.get(f"/objects?study_id={a.study['id']}", b).status_code == 404


def test_participants_read_wanted_names_only_in_their_study(api: Api) -> None:
    a, participant, _ = live_world(api)
    api.post("/objects", a.researcher, json={"name": "mug", "aliases": ["my secret label"], "study_id": a.study["id"]})
    assert api.get("/objects", participant).status_code == 403
    wanted = api.get(f"/studies/{a.study['id']}/wanted", participant)
    assert wanted.status_code == 200 and "my secret label" not in wanted.text
    assert set(wanted.json()[0]) == {"object_id", "name", "views", "bonus_points"}
    stranger = register(api, "stranger@example.org")
    refused = api.get(f"/studies/{a.study['id']}/wanted", stranger)
    assert refused.status_code == 403 and "join it first" in refused.json()["detail"]


def test_same_name_in_two_studies_are_two_objects(api: Api) -> None:
    a, participant, _ = live_world(api)
    second = make_study(api, a.researcher, name="Second")
    make_condition(api, a.researcher, second["id"], a.robot["id"])
    first_mug = api.post("/objects", a.researcher, json={"name": "mug", "study_id": a.study["id"]})
    second_mug = api.post("/objects", a.researcher, json={"name": "mug", "study_id": second["id"]})
    assert first_mug.status_code == second_mug.status_code == 201
    clash = api.post("/objects", a.researcher, json={"name": "mug", "study_id": second["id"]})
    assert clash.status_code == 409 and f"study {second['id']}" in clash.json()["detail"]
    record = upload(api, a.robot["token"], write_pcd(small_cloud()), metadata(raw_label="mug")).json()
    assert record["object_id"] == first_mug.json()["id"]  # the session's study's mug
