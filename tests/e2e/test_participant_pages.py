"""A participant in a real browser: sign up, find the demo study, join on the fly, begin a session."""

from __future__ import annotations

import re

import httpx
import pytest
from playwright.sync_api import expect

from tests.e2e.conftest import LiveServer, screenshot
from tests.e2e.participant import pass_tutorial

pytestmark = pytest.mark.slow


def test_docs_and_spa_are_served(live_server: LiveServer) -> None:
    assert httpx.get(f"{live_server.url}/docs").status_code == 200
    spec = httpx.get(f"{live_server.url}/api/v1/openapi.json").json()
    assert "/api/v1/appointments/{appointment_id}/begin" in spec["paths"]
    assert "CrowdGrasp" in httpx.get(f"{live_server.url}/study/1").text  # client-side routes fall back to the app
    assert httpx.get(f"{live_server.url}/api/v1/nothing-here").status_code == 404


def test_participant_signs_up_joins_and_begins(live_server: LiveServer, page) -> None:  # noqa: ANN001
    page.goto(live_server.url)
    expect(page.get_by_test_id("login-form")).to_be_visible()
    screenshot(page, "01-login")
    page.get_by_role("link", name="Sign up").first.click()
    page.get_by_test_id("name").fill("Pat")
    page.get_by_test_id("email").fill("pat@example.org")
    page.get_by_test_id("password").fill("short")
    page.get_by_test_id("submit").click()
    # the browser's own validation keeps the short password from being sent
    expect(page.get_by_test_id("register-form")).to_be_visible()
    page.get_by_test_id("password").fill("a-good-password")
    page.get_by_test_id("submit").click()
    expect(page.get_by_test_id("studies")).to_be_visible()
    expect(page.get_by_test_id("who")).to_have_text("Pat")
    screenshot(page, "02-studies")

    page.get_by_test_id("studies").get_by_role("link").first.click()
    page.get_by_test_id("join").click()
    screenshot(page, "03-tutorial")
    pass_tutorial(page)  # first session: the tutorial comes before the queue
    expect(page.get_by_test_id("queue-ready")).to_be_visible()
    screenshot(page, "03-your-turn")
    page.get_by_test_id("begin").click()
    expect(page.get_by_test_id("session")).to_be_visible()
    expect(page.get_by_test_id("session")).to_contain_text(re.compile(r"Robot: ws://"))
    # this server runs no robot: the page says so plainly and keeps trying
    expect(page.get_by_test_id("link-banner")).to_contain_text("Lost the link to the robot")
    screenshot(page, "04-session-no-robot")
    page.get_by_test_id("end-session").click()
    expect(page.get_by_test_id("summary")).to_contain_text("Thank you")
    screenshot(page, "04-summary")
    page.get_by_test_id("back-to-studies").click()
    expect(page.get_by_test_id("studies")).to_be_visible()


def test_second_participant_waits_in_the_live_queue(live_server: LiveServer, browser) -> None:  # noqa: ANN001
    first = browser.new_context(bypass_csp=True)  # as tests/e2e/conftest.py's pages
    second = browser.new_context(bypass_csp=True)
    try:
        p1, p2 = first.new_page(), second.new_page()
        for p, email in ((p1, "first@example.org"), (p2, "second@example.org")):
            p.goto(f"{live_server.url}/#/register")
            p.get_by_test_id("email").fill(email)
            p.get_by_test_id("password").fill("a-good-password")
            p.get_by_test_id("submit").click()
            expect(p.get_by_test_id("studies")).to_be_visible()
            p.get_by_test_id("studies").get_by_role("link").first.click()
        p1.get_by_test_id("join").click()
        pass_tutorial(p1)
        p1.get_by_test_id("begin").click()
        expect(p1.get_by_test_id("session")).to_be_visible()
        p2.get_by_test_id("join").click()
        pass_tutorial(p2)
        expect(p2.get_by_test_id("queue-waiting")).to_contain_text("number 1 in line")
        expect(p2.get_by_test_id("queue-waiting")).to_contain_text("Estimated wait")
        screenshot(p2, "05-queue-waiting")
        p1.get_by_test_id("end-session").click()
        # pushed over server-sent events: no reload
        expect(p2.get_by_test_id("queue-ready")).to_be_visible(timeout=10_000)
        screenshot(p2, "06-queue-called")
    finally:
        first.close()
        second.close()


def test_login_errors_are_shown_plainly(live_server: LiveServer, page) -> None:  # noqa: ANN001
    page.goto(live_server.url)
    page.get_by_test_id("email").fill("nobody@example.org")
    page.get_by_test_id("password").fill("wrong-password")
    page.get_by_test_id("submit").click()
    expect(page.get_by_test_id("error")).to_have_text("wrong email or password")
