"""The study list and pages every participant sees are answered from memory, and never stale: a new,
changed or deleted study or condition, from this process or another, shows at once (SQLite and
PostgreSQL). Staff answers are never kept."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from pathlib import Path

from backend.services.study_views import StudyViews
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


def _views_and_build(tmp_path: Path, ttl_s: float) -> tuple[StudyViews, list[int], threading.Event]:
    return StudyViews(ttl_s, f"sqlite:///{tmp_path / 'views.db'}"), [], threading.Event()


async def _ask(views: StudyViews, build: Callable[[], bytes], times: int) -> list[bytes]:
    return await asyncio.gather(*(views.answer("list", build) for _ in range(times)))


def test_requests_that_find_no_answer_share_one_build(tmp_path: Path) -> None:
    views, builds, release = _views_and_build(tmp_path, ttl_s=60)

    async def crowd() -> list[bytes]:
        asking = asyncio.ensure_future(_ask(views, lambda: _build_after(builds, release), 20))
        await asyncio.sleep(0.2)
        release.set()
        return await asking

    assert asyncio.run(crowd()) == [b"answer 1"] * 20
    assert len(builds) == 1


def _build_after(builds: list[int], release: threading.Event) -> bytes:
    builds.append(1)
    release.wait(5)
    return f"answer {len(builds)}".encode()


def test_an_answer_past_its_time_is_served_while_one_request_rebuilds_it(tmp_path: Path) -> None:
    views, builds, release = _views_and_build(tmp_path, ttl_s=0.05)

    async def scenario() -> tuple[list[bytes], bytes, float]:
        release.set()
        first = await views.answer("list", lambda: _build_after(builds, release))
        assert first == b"answer 1"
        await asyncio.sleep(0.1)  # past its time to live
        release.clear()
        rebuilding = asyncio.ensure_future(views.answer("list", lambda: _build_after(builds, release)))
        await asyncio.sleep(0.1)
        started = time.monotonic()
        meanwhile = await _ask(views, lambda: _build_after(builds, release), 10)  # no wait for the build
        waited = time.monotonic() - started
        release.set()
        return meanwhile, await rebuilding, waited

    meanwhile, rebuilt, waited = asyncio.run(scenario())
    assert meanwhile == [b"answer 1"] * 10 and waited < 0.5
    assert rebuilt == b"answer 2" and len(builds) == 2


def test_after_a_change_nobody_gets_the_old_answer(tmp_path: Path) -> None:
    views, builds, release = _views_and_build(tmp_path, ttl_s=60)

    async def scenario() -> list[bytes]:
        release.set()
        assert await views.answer("list", lambda: _build_after(builds, release)) == b"answer 1"
        views.cache.clear()  # what a committed change to a study does
        release.clear()
        asking = asyncio.ensure_future(_ask(views, lambda: _build_after(builds, release), 10))
        await asyncio.sleep(0.2)
        release.set()
        return await asking

    assert asyncio.run(scenario()) == [b"answer 2"] * 10
    assert len(builds) == 2
