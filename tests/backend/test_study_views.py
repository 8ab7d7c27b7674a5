"""The study list and pages every participant sees are answered from memory, and never stale: a new,
changed or deleted study or condition, from this process or another, shows at once (SQLite and
PostgreSQL). Staff answers are never kept."""

from __future__ import annotations

from tests.backend.conftest import Api, make_condition, make_robot, make_study, register, staff
from tests.backend.test_login_cache import _commit_in_another_process, _eventually, statements


def _names(api: Api, token: str) -> list[str]:
    response = api.get("/studies", token)
    assert response.status_code == 200, response.text
    return [s["name"] for s in response.json()]


def test_a_participants_repeated_reads_make_no_query(api: Api) -> None:
    researcher = staff(api)
    study = make_study(api, researcher, name="Kitchen")
    participant = register(api)
    assert _names(api, participant) == ["Kitchen"]
    assert api.get(f"/studies/{study['id']}", participant).status_code == 200
    with statements(api.settings.sqlalchemy_url) as sent:
        assert _names(api, participant) == ["Kitchen"]
        page = api.get(f"/studies/{study['id']}", participant)
    assert page.status_code == 200 and page.json()["can_edit"] is False
    assert sent == []


def test_changes_through_the_api_show_at_once(api: Api) -> None:
    researcher, admin = staff(api), staff(api, "admin", "admin@example.org")
    first = make_study(api, researcher, name="First")
    participant = register(api)
    assert _names(api, participant) == ["First"]
    assert api.get(f"/studies/{first['id']}", participant).json()["conditions"] == []
    make_study(api, researcher, name="Second")
    assert _names(api, participant) == ["First", "Second"]
    assert api.patch(f"/studies/{first['id']}", researcher, json={"name": "First, renamed"}).status_code == 200
    assert _names(api, participant) == ["First, renamed", "Second"]
    robot = make_robot(api, admin)
    make_condition(api, researcher, first["id"], robot["id"])
    assert [c["name"] for c in api.get(f"/studies/{first['id']}", participant).json()["conditions"]] == ["teleop"]
    # the researcher's own view depends on who asks: never the participants' copy
    assert api.get("/studies", researcher).json()[0]["can_edit"] is True


def test_a_change_committed_by_another_process_shows_at_once(api: Api) -> None:
    researcher = staff(api)
    study = make_study(api, researcher, name="Before")
    participant = register(api)
    listener = api.app.state.study_views.listener  # type: ignore[attr-defined]
    if listener is not None:
        assert listener.listening.wait(10)
    assert _names(api, participant) == ["Before"]
    assert api.get(f"/studies/{study['id']}", participant).json()["name"] == "Before"
    _commit_in_another_process(api.settings.sqlalchemy_url,
                               f"from backend.models import Study\n    db.get(Study, {study['id']}).name = 'After'")
    assert _eventually(lambda: _names(api, participant) == ["After"])
    assert _eventually(lambda: api.get(f"/studies/{study['id']}", participant).json()["name"] == "After")
