"""Backend commands of the ``crowdgrasp`` CLI: serve, users, worker, db."""

from __future__ import annotations

import logging
import os
import secrets
import signal
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import click
from sqlalchemy import select

from backend.core.config import Settings, get_settings
from backend.core.db import session_scope, utcnow
from backend.core.migrate import upgrade
from backend.core.security import new_token, token_digest
from backend.models import Condition, Robot, RobotKind, Role, Study, User
from backend.services import accounts
from crowdgrasp.stop_signals import StopSignals

log = logging.getLogger(__name__)

SEED_EMAIL = "researcher@crowdgrasp.local"
SIM_ROBOT_NAME = "sim-pr2"


def _settings(data_dir: Path | None) -> Settings:
    if data_dir is not None:
        os.environ["CROWDGRASP_DATA_DIR"] = str(data_dir)
        get_settings.cache_clear()
    return get_settings()


@click.group()
def db() -> None:
    """Database maintenance."""


@db.command("upgrade")
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help="Overrides CROWDGRASP_DATA_DIR.")
def db_upgrade(data_dir: Path | None) -> None:
    """Apply all migrations to the configured database."""
    settings = _settings(data_dir)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.sqlalchemy_url)
    click.echo(f"database at {settings.sqlalchemy_url} is up to date")


@click.command()
@click.option("--workers", is_flag=True, help="Also ask a Celery worker on every queue to answer.")
@click.option("--no-robots", is_flag=True, help="Leave out the robots' bridges.")
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help="Overrides CROWDGRASP_DATA_DIR.")
def health(workers: bool, no_robots: bool, data_dir: Path | None) -> None:
    """Print the full readiness report (GET /health?deep=true as researchers see it) from this install's own
    configuration, the database down included; exit 1 when a check failed."""
    import asyncio

    from backend.api.readiness import check_readiness

    report = asyncio.run(check_readiness(_settings(data_dir), workers=workers, robots=not no_robots))
    click.echo(report.model_dump_json(indent=2))
    if report.failed:
        raise SystemExit(1)


@click.group()
def users() -> None:
    """Manage accounts."""


@users.command("create")
@click.option("--email", required=True)
@click.option("--password", required=True, help="At least 8 characters.")
@click.option("--role", type=click.Choice([r.value for r in Role]), default=Role.researcher.value, show_default=True)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None)
def users_create(email: str, password: str, role: str, data_dir: Path | None) -> None:
    """Create an account (for scripting researcher and admin logins)."""
    if len(password) < 8:
        raise click.BadParameter("must be at least 8 characters", param_hint="--password")
    settings = _settings(data_dir)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.sqlalchemy_url)
    try:
        with session_scope(settings.sqlalchemy_url) as session:
            user = accounts.create_user(session, email, password, Role(role))
            user_id, stored_email = user.id, user.email
    except accounts.AccountError as exc:
        raise click.ClickException(exc.detail) from exc
    click.echo(f"created {role} {stored_email} (id {user_id})")


def seed(settings: Settings, sim_bridge_url: str) -> tuple[str, str | None, int, str, str]:
    """First start: a researcher login, the simulated robot and an on-the-fly demo study.

    Returns (email, password or None when it was made earlier, sim robot id, robot token, robot secret).
    The sim robot's credentials are re-issued on every start: this process owns that bridge.
    """
    login_file = settings.data_dir / "researcher-login.txt"
    password = None
    with session_scope(settings.sqlalchemy_url) as session:
        researcher_id = session.scalar(select(User.id).where(User.email == SEED_EMAIL))
        if researcher_id is None:
            password = secrets.token_urlsafe(9)
            researcher_id = accounts.create_user(session, SEED_EMAIL, password, Role.researcher,
                                                 display_name="Researcher").id
            login_file.write_text(f"{SEED_EMAIL}\n{password}\n")
            login_file.chmod(0o600)
        robot = session.scalar(select(Robot).where(Robot.name == SIM_ROBOT_NAME))
        token, secret = new_token(), secrets.token_urlsafe(24)[:32]
        if robot is None:
            robot = Robot(name=SIM_ROBOT_NAME, kind=RobotKind.sim, bridge_url=sim_bridge_url, secret=secret,
                          token_hash=token_digest(token), description="The simulated PR2 started by crowdgrasp serve")
            session.add(robot)
            session.flush()
            now = utcnow()
            study = Study(name="Pick and label household objects",
                          description="Drive the robot, pick up an object, tell us what it is, place it in the "
                                      "highlighted section.",
                          start_date=now - timedelta(minutes=1), end_date=now + timedelta(days=365),
                          session_minutes=10, on_the_fly_allowed=True, anonymous_allowed=True, repeatable=True,
                          owner_id=researcher_id)  # the seeded researcher sees and runs it from the dashboard
            session.add(study)
            session.flush()
            session.add(Condition(study_id=study.id, name="teleop", interface="teleop", robot_id=robot.id))
        else:
            robot.secret, robot.token_hash, robot.bridge_url = secret, token_digest(token), sim_bridge_url
        robot_id = robot.id
    return SEED_EMAIL, password, robot_id, token, secret


def seed_more_robots(settings: Settings, bridge_urls: list[str]) -> list[tuple[int, str, str]]:
    """Simulated robots 2, 3, … beside the seeded one (``serve --robots R``): one robot row each, named
    ``sim-pr2-2`` and on, with credentials re-issued on every start like the first one's.

    Returns (robot id, robot token, robot secret) per URL, in order."""
    robots: list[tuple[int, str, str]] = []
    with session_scope(settings.sqlalchemy_url) as session:
        for number, url in enumerate(bridge_urls, start=2):
            name = f"{SIM_ROBOT_NAME}-{number}"
            token, secret = new_token(), secrets.token_urlsafe(24)[:32]
            robot = session.scalar(select(Robot).where(Robot.name == name))
            if robot is None:
                robot = Robot(name=name, kind=RobotKind.sim, bridge_url=url, secret=secret, token_hash=token_digest(token),
                              description=f"Simulated PR2 number {number} started by crowdgrasp serve --robots")
                session.add(robot)
                session.flush()
            else:
                robot.secret, robot.token_hash, robot.bridge_url = secret, token_digest(token), url
            robots.append((robot.id, token, secret))
    return robots


@click.command()
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=8000, show_default=True, type=int)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None, help="Overrides CROWDGRASP_DATA_DIR.")
@click.option("--bridge-port", default=9090, show_default=True, type=int, help="Port of the simulated robot.")
@click.option("--no-bridge", is_flag=True, help="Do not start the simulated robot.")
@click.option("--no-worker", is_flag=True, help="Do not start a Celery worker.")
@click.option("--workers", "web_workers", type=click.IntRange(min=1), default=None,
              help="Uvicorn worker processes (default CROWDGRASP_WEB_WORKERS, 1).")
@click.option("--ros2", "use_ros2", is_flag=True,
              help="Run the simulated PR2 as a ROS 2 process of its own and the bridge over DDS (crowdgrasp[ros2]).")
@click.option("--domain-id", type=click.IntRange(0, 232), default=None,
              help="ROS 2 domain id of the sim and the bridge with --ros2 [$ROS_DOMAIN_ID, else 0].")
@click.option("--seed", "sim_seed", type=int, default=None,
              help="Random seed of the simulated PR2: its table layout and the bridge's highlighted sections.")
@click.option("--robots", "robot_count", type=click.IntRange(1, 16), default=1, show_default=True,
              help="Simulated robots, each with its own bridge on --bridge-port, --bridge-port + 1, …")
@click.option("--demo-study", "demo_minutes", type=click.IntRange(0, 24 * 60), default=0, show_default=True,
              help="Once up, run a simulated study of this many minutes (3 bot participants) in the background; 0: none.")
def serve(host: str, port: int, data_dir: Path | None, bridge_port: int, no_bridge: bool, no_worker: bool,
          web_workers: int | None, use_ros2: bool, domain_id: int | None, sim_seed: int | None,
          robot_count: int = 1, demo_minutes: int = 0) -> None:
    """Run the whole platform on the embedded default: API + frontend, a Celery worker, the simulated PR2.

    SIGTERM or SIGINT stops every child (worker, simulated robot) before this command exits."""
    if robot_count > 1 and (no_bridge or use_ros2):
        raise click.UsageError("--robots starts that many simulated PR2s, each with its bridge: it cannot go with --no-bridge or --ros2")
    if demo_minutes and no_bridge:
        raise click.UsageError("--demo-study needs the simulated robot, which --no-bridge does not start")
    if use_ros2 and no_bridge:
        raise click.UsageError("--ros2 runs the simulated PR2 and its bridge: it cannot go with --no-bridge")
    if sim_seed is not None and no_bridge:
        raise click.UsageError("--seed seeds the simulated PR2, which --no-bridge does not start")
    if use_ros2:
        _require_ros2()
    settings = _settings(data_dir)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.sqlalchemy_url)
    bridge_url = f"ws://{host}:{bridge_port}"
    email, password, robot_id, token, secret = seed(settings, bridge_url)
    more_robots = seed_more_robots(settings, [f"ws://{host}:{bridge_port + i}" for i in range(1, robot_count)])

    children: list[subprocess.Popen[bytes]] = []
    env = {**os.environ, "CROWDGRASP_DATA_DIR": str(settings.data_dir.resolve())}
    exe = [sys.executable, "-m", "crowdgrasp.cli"]
    # SIGTERM (systemd, docker stop) must end in the clean-up below, not kill this process outright:
    # uvicorn re-raises the signal it captured once it has shut down, and this handler then exits.
    stops = StopSignals()
    stops.install(signal.SIGTERM)
    try:
        # each child leads its own process group, so stopping it also stops what it started
        # (the Celery pool processes) and a terminal's Ctrl-C reaches only this process
        if not no_worker:
            # below the API's priority: on one machine a participant's page comes before a model build
            children.append(subprocess.Popen([*exe, "worker", "--concurrency", "1", "--nice", str(settings.serve_worker_nice)],
                                             env=env, start_new_session=True))
        # one seed for the table (sim) and the highlighted sections (the bridge's recorder)
        seeded = ["--seed", str(sim_seed)] if sim_seed is not None else []
        robot_mode = ["--sim"]
        if use_ros2:  # the sim as a robot on DDS, the bridge as one node of that graph, on one domain
            domain = str(domain_id if domain_id is not None else os.environ.get("ROS_DOMAIN_ID", "0"))
            env = {**env, "ROS_DOMAIN_ID": domain, "ROS_AUTOMATIC_DISCOVERY_RANGE":
                   os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")}  # discovery on loopback
            children.append(subprocess.Popen(
                [*exe, "sim", "--ros2", "--domain-id", domain, *seeded, "--spool-dir", str(settings.data_dir / "sim-ros2")],
                env=env, start_new_session=True))
            robot_mode = ["--ros2", "--domain-id", domain]
        if not no_bridge:
            children.append(subprocess.Popen(
                [*exe, "bridge", "--robot-id", str(robot_id), *robot_mode, *seeded, "--host", host, "--port", str(bridge_port),
                 "--backend-url", f"http://{host}:{port}", "--spool-dir", str(settings.data_dir / "bridge-spool")],
                env={**env, "CROWDGRASP_ROBOT_TOKEN": token, "CROWDGRASP_ROBOT_SECRET": secret}, start_new_session=True))
        for number, (more_id, more_token, more_secret) in enumerate(more_robots, start=2):
            more_seed = ["--seed", str(sim_seed + number - 1)] if sim_seed is not None else []
            children.append(subprocess.Popen(
                [*exe, "bridge", "--robot-id", str(more_id), "--sim", *more_seed, "--host", host,
                 "--port", str(bridge_port + number - 1), "--backend-url", f"http://{host}:{port}",
                 "--spool-dir", str(settings.data_dir / f"bridge-spool-{number}")],
                env={**env, "CROWDGRASP_ROBOT_TOKEN": more_token, "CROWDGRASP_ROBOT_SECRET": more_secret},
                start_new_session=True))
        if demo_minutes:  # bots that book, queue and pick while a new user looks at the dashboard
            children.append(subprocess.Popen(
                [*exe, "study", "simulate", "--url", f"http://{host}:{port}", "--participants", "3",
                 "--minutes", str(demo_minutes), "--robots", str(robot_count), "--no-progress"],
                env=env, start_new_session=True))
        _run_web(settings, host, port, bridge_url, email, password, robot_id, no_bridge, web_workers, stops)
    finally:
        _stop_children(children)


def _require_ros2() -> None:
    """Fail before anything starts when the ROS 2 wheels are missing; rclpy is looked up, not imported
    (the web process never loads it)."""
    import importlib.util

    if importlib.util.find_spec("rclpy") is None:
        raise click.ClickException("--ros2 needs ROS 2: pip install 'crowdgrasp[ros2]' "
                                   "(the ros-rclpy, ros-rmw-fastrtps-cpp and ros-*-msgs wheels, Python 3.11)")


def _run_web(settings: Settings, host: str, port: int, bridge_url: str, email: str, password: str | None, robot_id: int,
             no_bridge: bool, web_workers: int | None, stops: StopSignals) -> None:
    import uvicorn

    from backend.main import create_app

    class StoppableServer(uvicorn.Server):
        """uvicorn's server, which also stops for a SIGTERM that came before it started and whose
        ``SystemExit`` was dropped (see ``crowdgrasp.stop_signals``)."""

        async def on_tick(self, counter: int) -> bool:
            return stops.received is not None or await super().on_tick(counter)

    url = f"http://{host}:{port}"
    click.echo(f"\nCrowdGrasp is running at {url}  (API docs: {url}/docs)")
    if password:
        click.echo(f"Researcher login: {email} / {password}  (also saved in {settings.data_dir / 'researcher-login.txt'})")
    else:
        click.echo(f"Researcher login: {email}, password in {settings.data_dir / 'researcher-login.txt'}")
    if not no_bridge:
        click.echo(f"Simulated PR2 (robot {robot_id}) at {bridge_url}")
    click.echo("")
    workers = web_workers or settings.web_workers
    # the app reads X-Forwarded-For itself, from CROWDGRASP_TRUSTED_PROXIES only (backend/core/forwarded.py)
    options = {"host": host, "port": port, "log_level": "info", "access_log": settings.web_access_log,
               "timeout_keep_alive": int(settings.web_keep_alive_seconds), "proxy_headers": False}
    stops.exit_if_received()
    if workers > 1:  # each process builds its app from the same environment (backend.asgi)
        uvicorn.run("backend.asgi:app", workers=workers, **options)  # type: ignore[arg-type]
    else:
        StoppableServer(uvicorn.Config(create_app(settings), **options)).run()  # type: ignore[arg-type]
    stops.exit_if_received()


def _stop_children(children: list[subprocess.Popen[bytes]], grace_s: float = 10.0) -> None:
    """SIGTERM to each child's process group, then SIGKILL to whatever is left of it after ``grace_s``
    (a worker finishing a long task; with acks_late its task goes back to the queue)."""
    for signum in (signal.SIGTERM, signal.SIGINT):  # a second signal must not cut the clean-up short
        signal.signal(signum, signal.SIG_IGN)
    for child in children:
        _signal_group(child, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for child in children:
        try:
            child.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            log.warning("child %d did not stop within %.0f s of SIGTERM: killing it", child.pid, grace_s)
    for child in children:
        _signal_group(child, signal.SIGKILL)  # the group's stragglers, e.g. pool processes
        child.wait()


def _signal_group(child: subprocess.Popen[bytes], signum: int) -> None:
    try:
        os.killpg(child.pid, signum)
    except (ProcessLookupError, PermissionError):
        pass  # the whole group has already gone


@click.command()
@click.option("--concurrency", default=2, show_default=True, type=int)
@click.option("--queues", default="builds,registration,recognition", show_default=True)
@click.option("--loglevel", default="INFO", show_default=True)
@click.option("--nice", "niceness", type=click.IntRange(0, 19), default=0, show_default=True,
              help="Lower this worker's CPU priority by this much (as nice(1)), e.g. beside the API on one machine.")
def worker(concurrency: int, queues: str, loglevel: str, niceness: int) -> None:
    """Run a Celery worker on the configured broker (embedded SQLite transport by default)."""
    from backend.core.celery_app import get_celery

    if niceness:
        os.nice(niceness)  # before the pool forks: its processes inherit it
        _nice_own_autogroup(niceness)

    get_celery().worker_main(["worker", f"--concurrency={concurrency}", f"--queues={queues}",
                              f"--loglevel={loglevel}", "--without-gossip", "--without-mingle"])


def _nice_own_autogroup(niceness: int, autogroup: Path = Path("/proc/self/autogroup")) -> bool:
    """Give this process's scheduler autogroup the same niceness, where it is the group's only member.

    With Linux's autogroup scheduling (``kernel.sched_autogroup_enabled``, on in most distributions)
    every session is a group, the CPU is shared fairly between groups, and a process's own niceness
    counts only within its group: a worker that leads its own session (``crowdgrasp serve`` starts it
    so, as systemd does) took as much CPU at nice 10 as the API beside it. The group's niceness is set
    only when this process leads its session, so a worker started from a shell never slows the shell's
    other programs. Returns whether it was set."""
    if os.getsid(0) != os.getpid() or not autogroup.exists():
        return False
    try:
        autogroup.write_text(str(niceness))
    except OSError as exc:  # a kernel without autogroups, or a read-only /proc
        log.info("could not set this worker's autogroup niceness: %s", exc)
        return False
    return True


@click.command("import")
@click.argument("directory", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--study", "study_id", type=int, default=None, help="Attach the records to this study.")
@click.option("--data-dir", type=click.Path(path_type=Path), default=None)
def dataset_import(directory: Path, study_id: int | None, data_dir: Path | None) -> None:
    """Import a dataset folder (manifest.csv with cloud,label + clouds) as grasp records.

    Every row is checked first; if any is bad, nothing is imported and every problem is listed.
    Re-importing the same folder adds nothing twice."""
    from backend.core.blobstore import BlobStore
    from backend.services import datasets
    from backend.services.errors import ServiceError

    settings = _settings(data_dir)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.sqlalchemy_url)
    try:
        with session_scope(settings.sqlalchemy_url) as session:
            report = datasets.import_folder(session, BlobStore(settings.blob_root), directory, settings, study_id)
            if report.problems:
                session.rollback()
    except ServiceError as exc:
        raise click.ClickException(exc.detail) from exc
    if report.problems:
        for problem in report.problems:
            click.echo(f"error: {problem}", err=True)
        raise click.ClickException(f"nothing imported: {len(report.problems)} problem(s) in {directory}")
    click.echo(f"imported {report.imported} clouds from {directory}"
               + (f" ({report.already_present} were already imported)" if report.already_present else ""))


@click.command("export")
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
@click.option("--study", "study_id", type=int, required=True)
@click.option("--data-dir", type=click.Path(path_type=Path), default=None)
def dataset_export(directory: Path, study_id: int, data_dir: Path | None) -> None:
    """Export a study's labelled, successful grasps as a dataset folder (manifest.csv + PCD clouds)."""
    from backend.core.blobstore import BlobStore
    from backend.services import datasets
    from backend.services.errors import ServiceError

    settings = _settings(data_dir)
    upgrade(settings.sqlalchemy_url)
    try:
        with session_scope(settings.sqlalchemy_url) as session:
            count = datasets.export_to_folder(session, BlobStore(settings.blob_root), study_id, directory)
    except ServiceError as exc:
        raise click.ClickException(exc.detail) from exc
    click.echo(f"exported {count} clouds of study {study_id} to {directory}")
