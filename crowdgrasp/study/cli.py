"""``crowdgrasp study``: run a simulated study with bot participants."""

from __future__ import annotations

import json
import logging
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import click

from crowdgrasp.stop_signals import StopSignals
from crowdgrasp.study.simulate import Progress, own_platform, plan, researcher_login, simulate

log = logging.getLogger(__name__)


@click.group()
def study() -> None:
    """Studies from the command line."""


@study.command("simulate")
@click.option("--participants", type=click.IntRange(1, 200), required=True, help="Bot participants.")
@click.option("--minutes", type=click.IntRange(1, 24 * 60), required=True, help="How long the study runs.")
@click.option("--robots", type=click.IntRange(1, 16), default=1, show_default=True, help="Simulated robots to share.")
@click.option("--url", default=None, help="A running platform (e.g. http://127.0.0.1:8000); default: start one.")
@click.option("--data-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="The platform's data dir: where to start one (default: a fresh temporary one), or whose "
                   "researcher-login.txt to use with --url (default: CROWDGRASP_DATA_DIR).")
@click.option("--email", default=None, help="Researcher login with --url (default: from researcher-login.txt).")
@click.option("--password", default=None, help="Its password.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seeds the bots' choices and labels, and the robots' tables.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the report (with what each bot did) to this file.")
@click.option("--no-progress", is_flag=True, help="No progress bar (in the background, e.g. serve --demo-study).")
def simulate_command(participants: int, minutes: int, robots: int, url: str | None, data_dir: Path | None,
                     email: str | None, password: str | None, seed: int, json_out: Path | None, no_progress: bool) -> None:
    """Bot participants run a study end to end: they sign up, book slots or queue on the fly, teleoperate
    the robots over rosbridge (find an object in the head Kinect cloud, pick it up, label it with crowd
    noise, place it in the highlighted section); then the labels are curated with the dashboard's
    suggestions, models built, recognition evaluated, and the study report printed.

    Without --url it starts its own platform (crowdgrasp serve --robots R) and stops it at the end."""
    for chatty in ("httpx", "twisted", "roslibpy"):  # a line per request or connection drowns the progress bar
        logging.getLogger(chatty).setLevel(logging.WARNING)
    the_plan = plan(participants, minutes, robots, seed)
    stop = threading.Event()
    # Ctrl-C: the bots end their sessions and the loop closes on what was collected; SIGTERM (serve stopping
    # its --demo-study, systemd): stop now, which still stops a platform this command started
    signal.signal(signal.SIGINT, lambda s, f: _interrupt(stop))
    # the bots stop even if Python drops the SystemExit (see crowdgrasp.stop_signals); the checks below
    # then end the command before it closes the loop
    stops = StopSignals(on_signal=lambda _signum: stop.set())
    stops.install(signal.SIGTERM)
    if url is None:
        folder = data_dir or Path(tempfile.mkdtemp(prefix="crowdgrasp-study-"))
        click.echo(f"starting crowdgrasp serve with {robots} simulated robot(s) in {folder} ...", err=True)
        with own_platform(folder, robots, seed) as own_url:
            login = (email, password) if email and password else researcher_login(folder)
            report = _run(own_url, login, the_plan, stop, no_progress, stops)
    else:
        if email and password:
            login = (email, password)
        else:
            from backend.core.config import get_settings

            try:
                login = researcher_login(data_dir or get_settings().data_dir)
            except ValueError as exc:
                raise click.BadParameter(str(exc), param_hint="--email/--password") from exc
        report = _run(url.rstrip("/"), login, the_plan, stop, no_progress, stops)
    click.echo(format_report(report))
    if json_out is not None:
        json_out.write_text(json.dumps(report, indent=2, default=str))
        click.echo(f"report written to {json_out}")


def _interrupt(stop: threading.Event) -> None:
    if stop.is_set():
        raise SystemExit(130)  # a second Ctrl-C: stop at once
    click.echo("\nstopping: the participants end their sessions (Ctrl-C again to quit now)", err=True)
    stop.set()


def _run(url: str, login: tuple[str, str], the_plan: Any, stop: threading.Event, quiet: bool,
         stops: StopSignals) -> dict[str, Any]:
    click.echo(f"study: {the_plan.participants} participants, {the_plan.minutes} min, {the_plan.robots} robot(s), "
               f"{the_plan.session_minutes}-min sessions, {the_plan.bookers} book slots, the rest queue", err=True)

    def stage(text: str) -> None:  # each step of the run begins here: a signal whose exit was dropped ends it
        stops.exit_if_received()
        if quiet:
            log.info("%s", text)

    if quiet:
        return simulate(url, *login, the_plan, Progress(stage=stage), stop)

    bar: Any = click.progressbar(length=the_plan.participants, label="sessions done (0 grasps)", show_pos=True,
                                 file=sys.stderr)
    with bar:
        def sessions(done: int, total: int, captured: int) -> None:
            bar.label = f"sessions done ({captured} grasps)"  # read at every render
            bar.update(done - bar.pos)

        report = simulate(url, *login, the_plan, Progress(sessions=sessions, stage=stage), stop)
    return report


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def format_report(report: dict[str, Any]) -> str:
    """The study report as text: the figures, the objects, the confusion matrix."""
    s, g, labels = report["sessions"], report["grasps"], report["labels"]
    lines = [
        f"Study {report['study_id']}: {report['study_name']}",
        f"  participants          {report['participants']}",
        f"  sessions              {s['total']} ({s['completed']} completed, {s['ended_early']} ended early, "
        f"{s['running']} running), {s['hours']:.2f} h",
        f"  grasps                {g['total']}" + (f", {g['per_hour']:.1f} per hour" if g.get("per_hour") is not None else ""),
        f"  grasp success rate    {_rate(g.get('success_rate'))}",
        f"  placement hits        {g['placement_hits']} of {g['placement_attempts']} ({_rate(g.get('placement_hit_rate'))})",
        f"  labelled records      {labels['labelled_records']} ({labels['unlabelled_records']} unlabelled), "
        f"{labels['distinct_raw_labels']} distinct labels onto {labels['objects']} objects",
        f"  label agreement       before curation {_rate(labels.get('agreement_before'))}, "
        f"after {_rate(labels.get('agreement_after'))}",
        f"  models per object     {report['models_per_object']:.2f}" if report.get("models_per_object") is not None
        else "  models per object     -",
    ]
    if report.get("objects"):
        lines.append("  objects               records  models  agreement")
        for o in report["objects"]:
            lines.append(f"    {o['name'][:20]:<20}{o['records']:>8}{o['models']:>8}  {_rate(o.get('agreement'))}")
    bots = (report.get("simulation") or {}).get("bots")
    if bots:
        tries, picked = sum(b["attempts"] for b in bots), sum(b["captured"] for b in bots)
        lines.append(f"  bots' pickup tries    {tries}, {picked} captured ({_rate(picked / tries if tries else None)}); "
                     f"{sum(b['session_id'] is not None for b in bots)} of {len(bots)} got a session")
    evaluation = report.get("evaluation")
    if evaluation:
        lines.append(f"  recognition accuracy  {100 * evaluation['accuracy_mean']:.1f}% ± {100 * evaluation['accuracy_std']:.1f}% "
                     f"({evaluation['iterations']} iterations)")
        names = evaluation["confusion"]["labels"]
        columns = evaluation["confusion"].get("predicted") or names
        width = max([len(n) for n in names] + [6])
        lines.append("  confusion (rows: true, columns: recognised)")
        lines.append("    " + " " * width + "".join(f"{n[:8]:>9}" for n in columns))
        for name, row in zip(names, evaluation["confusion"]["matrix"]):
            lines.append(f"    {name:<{width}}" + "".join(f"{v:>9}" for v in row))
    else:
        lines.append("  recognition accuracy  - (no finished evaluation)")
    return "\n".join(lines)
