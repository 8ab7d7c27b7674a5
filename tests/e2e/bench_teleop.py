"""Teleoperation page benchmark: `.venv/bin/python -m tests.e2e.bench_teleop [--runs N] [--json OUT]`.

Builds nothing: it measures the built frontend (frontend/dist, `npm run build`) against the real platform
and the simulated PR2 on loopback, in Debian's Chromium with software WebGL:

- the gzipped JavaScript the teleop page loads (target ≤ 900 kB);
- the first camera frame on screen after the session page opens (a reload; target ≤ 2 s), and after the
  click on "Start my session";
- marker drag to pose goal published (target ≤ 50 ms): pointer event to the rosbridge `publish` being sent;
- one scripted pick-label-place cycle (target ≤ 90 s).
"""

from __future__ import annotations

import argparse
import gzip
import json
import statistics
import tempfile
import time
from pathlib import Path

from tests.e2e.conftest import CHROMIUM, GL_ARGS, ROOT, running_robot_platform
from tests.e2e.participant import drag_marker, pass_tutorial, pick_label_place, settle, sign_up

DIST = ROOT / "frontend" / "dist"


def teleop_js_gzip_bytes() -> tuple[int, list[tuple[str, int]]]:
    """Every JS file under dist/assets: the entry, the teleop chunk and roslib's transport chunks."""
    sizes = [(path.name, len(gzip.compress(path.read_bytes(), 9))) for path in sorted((DIST / "assets").glob("*.js"))]
    if not sizes:
        raise SystemExit("frontend/dist has no JavaScript: run `cd frontend && npm run build` first")
    return sum(size for _, size in sizes), sizes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="page opens for the first-frame figure")
    parser.add_argument("--drags", type=int, default=10, help="marker drags for the latency figure")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    total, files = teleop_js_gzip_bytes()
    results: dict[str, object] = {"teleop_js_gzip_kB": round(total / 1000, 1),
                                  "js_files": {name: round(size / 1000, 1) for name, size in files}}
    with tempfile.TemporaryDirectory() as tmp, running_robot_platform(Path(tmp)) as platform, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=GL_ARGS, headless=True)
        context = browser.new_context(viewport={"width": 1280, "height": 860}, bypass_csp=True)  # as tests/e2e/conftest.py
        page = context.new_page()
        page.set_default_timeout(20_000)
        sign_up(page, platform.url, "bench@example.org")
        page.get_by_test_id("studies").get_by_role("link").first.click()
        page.get_by_test_id("join").click()
        pass_tutorial(page)
        # from the click on "Start my session" (the backend's begin, the page, the robot link) to the picture
        clicked_at = page.evaluate("performance.now()")
        page.get_by_test_id("begin").click()
        page.wait_for_function("window.crowdgraspTeleop && window.crowdgraspTeleop.firstFrameAt() !== null", timeout=20_000)
        results["begin_click_to_first_frame_ms"] = round(page.evaluate("window.crowdgraspTeleop.firstFrameAt()") - clicked_at)

        # the session page opening afresh (a reload): ms from navigation start to the first frame decoded on screen
        first_frames, marks = [], []
        for _ in range(args.runs):
            page.reload()
            page.wait_for_function("window.crowdgraspTeleop && window.crowdgraspTeleop.firstFrameAt() !== null", timeout=20_000)
            first_frames.append(page.evaluate("window.crowdgraspTeleop.firstFrameAt()"))
            marks.append(page.evaluate("Object.fromEntries(performance.getEntriesByType('mark').map(m => [m.name, Math.round(m.startTime)]))"))
        results["first_frame_ms"] = {"median": round(statistics.median(first_frames)), "max": round(max(first_frames)),
                                     "runs": [round(x) for x in first_frames], "marks": marks}

        # marker drag to goal published
        page.wait_for_function("window.crowdgraspTeleop.toolPosition('l') !== null")
        settle(page, "l")
        firsts = []
        before = len(page.evaluate("window.crowdgraspTeleop.goalLatenciesMs()"))
        for i in range(args.drags):
            drag_marker(page, "l", "x+" if i % 2 else "y+", 25 if i % 2 else -25, 0, steps=6)
            firsts.append(page.evaluate("window.crowdgraspTeleop.goalLatencyMs()"))
            time.sleep(0.25)
        every = page.evaluate("window.crowdgraspTeleop.goalLatenciesMs()")[before:]
        every.sort()
        results["drag_to_goal_ms"] = {
            "first_of_drag_median": round(statistics.median(firsts), 1), "first_of_drag_max": round(max(firsts), 1),
            "all_goals_median": round(statistics.median(every), 1), "all_goals_p95": round(every[int(0.95 * (len(every) - 1))], 1),
            "goals": len(every)}

        # the scripted pick-label-place cycle
        settle(page, "l", timeout=20)
        started = time.time()
        pick = pick_label_place(page, "bench fruit")
        results["pick_label_place_s"] = {"total": round(time.time() - started, 1), "from_assist_click": round(pick.cycle_s, 1)}
        browser.close()

    targets = {"teleop_js_gzip_kB": 900, "first_frame_ms": 2000, "drag_to_goal_ms": 50, "pick_label_place_s": 90}
    print("teleop page benchmark (loopback, software WebGL)")
    print(f"  teleop JS, gzipped:       {results['teleop_js_gzip_kB']} kB (target <= {targets['teleop_js_gzip_kB']})")
    ff = results["first_frame_ms"]
    print(f"  first camera frame:       {ff['median']} ms median, {ff['max']} ms max after the page opens (target <= 2000)")  # type: ignore[index]
    for run, m in zip(ff["runs"], ff["marks"]):  # type: ignore[index]
        print(f"    {run} ms: " + ", ".join(f"{k} {v}" for k, v in sorted(m.items(), key=lambda kv: kv[1])))
    print(f"    from the 'Start my session' click (includes the backend's begin): {results['begin_click_to_first_frame_ms']} ms")
    dl = results["drag_to_goal_ms"]
    print(f"  marker drag -> goal sent: first goal of a drag {dl['first_of_drag_median']} ms median, {dl['first_of_drag_max']} ms max;"  # type: ignore[index]
          f" every goal (throttled to 20 Hz) {dl['all_goals_median']} ms median, {dl['all_goals_p95']} ms p95 (target <= 50)")  # type: ignore[index]
    pk = results["pick_label_place_s"]
    print(f"  pick-label-place cycle:   {pk['total']} s ({pk['from_assist_click']} s from the assist click) (target <= 90)")  # type: ignore[index]
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
