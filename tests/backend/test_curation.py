"""Label curation: the crowd's labels grouped with spelling and cloud suggestions, assigned onto objects
in bulk (one transaction), and the labellers' agreement per object."""

from __future__ import annotations

import pytest

from backend.models import CanonicalObject, Grasp, ObjectModelRow
from backend.services.curation import edit_distance, normalise, spelling_detail
from tests.backend.conftest import Api, make_study, now, table_counts
from tests.backend.test_dashboard_api import account, live_world


@pytest.mark.parametrize(("label", "expected"), [
    ("Coffee  Mugs!", "coffee mug"), ("boxes", "box"), ("berries", "berry"), ("glass", "glass"), ("bus", "bus"),
])
def test_normalise(label: str, expected: str) -> None:
    assert normalise(label) == expected


def test_spelling_finds_case_plurals_and_typos_but_not_other_words() -> None:
    assert "case" in spelling_detail("MUG", "mug")
    assert "plural" in spelling_detail("mugs", "mug")
    assert "1 letter" in spelling_detail("mgu", "mug")  # a swap of two letters is one edit
    assert "2 letters" in spelling_detail("pringels cann", "pringles can")
    assert spelling_detail("bowl", "mug") is None and spelling_detail("cap", "cup") is not None
    assert edit_distance("kitten", "sitting", 5) == 3 and edit_distance("abc", "xyzabc", 1) == 2


def _records(api: Api, session_id: int | None, study_id: int, robot_id: int, labels: dict[str, int]) -> dict[str, list[int]]:
    ids: dict[str, list[int]] = {}
    with api.session() as db:
        for label, count in labels.items():
            for _ in range(count):
                grasp = Grasp(session_id=session_id, study_id=study_id, robot_id=robot_id, captured_at=now(),
                              raw_label=label, cloud_sha256="0" * 64, cloud_format="pcd", cloud_points=10,
                              cloud_has_color=False, success=True, extra={})
                db.add(grasp)
                db.flush()
                ids.setdefault(label, []).append(grasp.id)
        db.commit()
    return ids


def test_labels_suggest_assign_in_bulk_and_measure_agreement(api: Api) -> None:
    w, _, session_id = live_world(api)
    study = w.study["id"]
    ids = _records(api, session_id, study, w.robot["id"],
                   {"Mug": 3, "mugs": 1, "mgu": 1, "coffee cup": 2, "bowl": 2})
    with api.session() as db:
        mug = CanonicalObject(study_id=study, name="mug", aliases=["tasse"])
        db.add(mug)
        db.flush()
        # A built model of the study that merged two "Mug" views with both "coffee cup" views.
        views = [{"view_id": str(g), "transform": []} for g in ids["Mug"][:2] + ids["coffee cup"]]
        db.add(ObjectModelRow(study_id=study, label="mug", object_id=mug.id, blob_sha256="0" * 64, points=10,
                              views=views, grasps=[]))
        db.commit()
        mug_id = mug.id
    # Another study's records with the same label stay as they are.
    other_study = make_study(api, w.researcher, name="Other")
    elsewhere = _records(api, None, other_study["id"], w.robot["id"], {"Mug": 1})["Mug"][0]

    groups = {g["raw_label"]: g for g in api.get(f"/studies/{study}/labels", w.researcher).json()}
    assert [groups[k]["records"] for k in ("Mug", "mugs", "mgu", "coffee cup", "bowl")] == [3, 1, 1, 2, 2]
    assert list(groups)[0] == "Mug"  # most records first
    by_reason = {label: {(s["reason"], s["object_id"], s["name"]) for s in g["suggestions"]} for label, g in groups.items()}
    assert ("spelling", mug_id, "mug") in by_reason["Mug"]
    assert ("spelling", mug_id, "mug") in by_reason["mugs"]
    assert ("spelling", mug_id, "mug") in by_reason["mgu"]
    assert ("spelling", None, "Mug") in by_reason["mugs"]  # the study's likelier spelling of itself
    assert by_reason["coffee cup"] == {("clouds", mug_id, "mug")}
    assert "2 of its records merged into model" in groups["coffee cup"]["suggestions"][0]["detail"]
    assert by_reason["bowl"] == set() and groups["bowl"]["object_id"] is None

    before = table_counts(api)
    for bad, code in (({"raw_labels": ["Mug", "never written"], "object_id": mug_id}, 422),
                      ({"raw_labels": ["Mug"], "object_id": mug_id, "new_object_name": "x"}, 422),
                      ({"raw_labels": ["Mug"]}, 422),
                      ({"raw_labels": ["Mug"], "object_id": 424242}, 404),
                      ({"raw_labels": ["bowl"], "new_object_name": "mug"}, 409)):
        refused = api.post(f"/studies/{study}/labels/assign", w.researcher, json=bad)
        assert refused.status_code == code, (bad, refused.text)
    assert table_counts(api) == before
    assert api.get(f"/studies/{study}/labels", w.researcher).json()[0]["object_id"] is None  # nothing changed

    assigned = api.post(f"/studies/{study}/labels/assign", w.researcher,
                        json={"raw_labels": ["Mug", "mugs", "mgu", "coffee cup"], "object_id": mug_id})
    assert assigned.status_code == 200, assigned.text
    assert assigned.json()["updated"] == 7
    # "Mug" is the name but for case: no alias needed for it
    assert assigned.json()["object"]["aliases"] == sorted(["tasse", "mugs", "mgu", "coffee cup"])
    assert api.get(f"/grasps/{elsewhere}", w.researcher).json()["object_id"] is None
    bowls = api.post(f"/studies/{study}/labels/assign", w.researcher,
                     json={"raw_labels": ["bowl"], "new_object_name": "cereal bowl"}).json()
    assert bowls["updated"] == 2 and bowls["object"]["name"] == "cereal bowl" and bowls["object"]["aliases"] == ["bowl"]
    regrouped = {g["raw_label"]: g for g in api.get(f"/studies/{study}/labels", w.researcher).json()}
    assert regrouped["mugs"]["object_name"] == "mug" and regrouped["coffee cup"]["suggestions"] == []

    agreement = {a["name"]: a for a in api.get(f"/studies/{study}/objects/agreement", w.researcher).json()}
    assert agreement["mug"]["records"] == 7
    assert agreement["mug"]["labels"][0] == {"raw_label": "Mug", "count": 3}
    assert agreement["mug"]["agreement"] == pytest.approx(4 / 7)  # Mug ×3 and mugs read as one label
    assert agreement["cereal bowl"]["agreement"] == 1.0

    stranger = account(api, "researcher")
    for path in (f"/studies/{study}/labels", f"/studies/{study}/objects/agreement"):
        assert api.get(path, stranger).status_code == 404  # another researcher's study: as if it did not exist
    assert api.post(f"/studies/{study}/labels/assign", stranger,
                    json={"raw_labels": ["bowl"], "object_id": mug_id}).status_code == 404


def test_the_study_simulations_curation_joins_labels_used_as_often(api: Api) -> None:
    """``study simulate`` accepts the dashboard's suggestions as a researcher would: two spellings of one
    name with a record each end as one group (the suggested spelling leads), a plural joins its singular,
    a label whose suggestion names an existing object goes to it, an unrelated label stays alone."""
    from crowdgrasp.study.simulate import group_labels

    w, _, session_id = live_world(api)
    study = w.study["id"]
    _records(api, session_id, study, w.robot["id"],
             {"gluestick": 1, "glue stick": 1, "lemons": 1, "lemon": 2, "Soap": 1, "lime": 1})
    with api.session() as db:
        soap = CanonicalObject(study_id=study, name="soap", aliases=[])
        db.add(soap)
        db.commit()
        soap_id = soap.id
    groups = api.get(f"/studies/{study}/labels", w.researcher).json()
    joined = {leader: (sorted(labels), object_id) for leader, labels, object_id in group_labels(groups)}
    assert joined == {"glue stick": (["glue stick", "gluestick"], None), "lemon": (["lemon", "lemons"], None),
                      "Soap": (["Soap"], soap_id), "lime": (["lime"], None)}
