"""Robots (admin): where each bridge listens, its shared MAC secret and its token."""

from __future__ import annotations

import asyncio
import logging
import secrets
from datetime import datetime
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import APIRouter, HTTPException, Path, Request, status
from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from backend.api.deps import AdminUser, CurrentRobot, ItemId, ResearcherUser, SessionDep, SettingsDep, get_or_404
from backend.api.routes.sessions import session_out
from backend.core.db import utcnow
from backend.core.security import new_token, token_digest
from backend.models import Grasp, Robot, RobotSession, SessionGrant, SessionStatus
from backend.schemas import (
    GrantWatchIn,
    GrantWatchOut,
    HeartbeatIn,
    Message,
    RobotCredentials,
    RobotHealthOut,
    RobotIn,
    RobotOut,
    RobotUpdate,
    SessionOut,
)
from backend.services.grant_watch import SessionChanges, wait_for_change

log = logging.getLogger(__name__)

#: How long the health page waits for a bridge to accept a TCP connection before calling it unreachable.
PROBE_TIMEOUT_S = 1.0

router = APIRouter(tags=["robots"])


def _credentials(robot: Robot, token: str) -> RobotCredentials:
    return RobotCredentials(**RobotOut.model_validate(robot).model_dump(), secret=robot.secret, token=token)


@router.get("/robots", response_model=list[RobotOut])
def list_robots(_: ResearcherUser, db: SessionDep) -> list[Robot]:
    """Registered robots (researcher or admin). Secrets are never listed."""
    return list(db.scalars(select(Robot).order_by(Robot.id)))


async def probe_bridge(url: str, timeout_s: float = PROBE_TIMEOUT_S) -> tuple[bool, str]:
    """Whether a TCP connection to the bridge URL's host and port opens within the timeout (on the event
    loop, without blocking it), and why not."""
    try:
        parts = urlsplit(url)
        host = parts.hostname
        port = parts.port or (443 if parts.scheme == "wss" else 80)
    except ValueError as exc:
        return False, f"bad bridge URL: {exc}"
    if not host:
        return False, "the bridge URL names no host"
    try:
        _, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout_s)
    except TimeoutError:
        return False, f"no answer from {host}:{port} within {timeout_s:g} s"
    except OSError as exc:
        return False, f"{host}:{port}: {exc.strerror or exc}"
    writer.close()
    try:
        await writer.wait_closed()
    except OSError:
        pass
    return True, ""


def _health_rows(db: SessionDep) -> tuple[list[Robot], dict[int, datetime]]:
    robots = list(db.scalars(select(Robot).order_by(Robot.id)))
    last = {robot_id: at for robot_id, at in db.execute(
        select(Grasp.robot_id, func.max(Grasp.captured_at)).where(Grasp.robot_id.is_not(None)).group_by(Grasp.robot_id))
        if robot_id is not None}
    return robots, last


@router.get("/robots/health", response_model=list[RobotHealthOut])
async def robots_health(_: ResearcherUser, db: SessionDep) -> list[RobotHealthOut]:
    """Per robot (researcher or admin): whether its bridge accepts a connection now (probed by the
    backend, all robots at once, at most a second each), what its last heartbeat reported (simulation
    rate, spooled records, connected clients) and when, and its newest grasp record."""
    robots, last_grasp = await run_in_threadpool(_health_rows, db)
    probes = await asyncio.gather(*(probe_bridge(r.bridge_url) for r in robots))
    for robot, (ok, why) in zip(robots, probes):
        if not ok:
            log.info("robot %d's bridge %s is unreachable: %s", robot.id, robot.bridge_url, why)
    now = utcnow()
    return [RobotHealthOut(
        robot_id=r.id, name=r.name, kind=r.kind, bridge_url=r.bridge_url, reachable=ok, reachable_detail=why,
        checked_at=now, sim_rate_hz=r.sim_rate_hz, spooled_records=r.spooled_records,
        connected_clients=r.connected_clients, last_heartbeat_at=r.last_heartbeat_at,
        heartbeat_age_seconds=(now - r.last_heartbeat_at).total_seconds() if r.last_heartbeat_at else None,
        last_grasp_at=last_grasp.get(r.id)) for r, (ok, why) in zip(robots, probes)]


@router.post("/robots", response_model=RobotCredentials, status_code=status.HTTP_201_CREATED)
def create_robot(body: RobotIn, _: AdminUser, db: SessionDep) -> RobotCredentials:
    """Register a robot (admin). The answer carries the MAC secret and the robot token, once: give them to the bridge."""
    if db.scalar(select(Robot.id).where(Robot.name == body.name)) is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"a robot named {body.name!r} already exists")
    token = new_token()
    robot = Robot(name=body.name, kind=body.kind, bridge_url=body.bridge_url, description=body.description,
                  secret=body.secret or secrets.token_urlsafe(24)[:32], token_hash=token_digest(token))
    db.add(robot)
    db.commit()
    return _credentials(robot, token)


@router.get("/robots/{robot_id}", response_model=RobotOut)
def read_robot(robot_id: ItemId, _: ResearcherUser, db: SessionDep) -> Robot:
    """One robot (researcher or admin)."""
    return get_or_404(db, Robot, robot_id, "robot")


@router.patch("/robots/{robot_id}", response_model=RobotOut)
def update_robot(robot_id: ItemId, body: RobotUpdate, _: AdminUser, db: SessionDep) -> Robot:
    """Rename a robot or move its bridge (admin)."""
    robot: Robot = get_or_404(db, Robot, robot_id, "robot")
    if body.name is not None and body.name != robot.name:
        if db.scalar(select(Robot.id).where(Robot.name == body.name)) is not None:
            raise HTTPException(status.HTTP_409_CONFLICT, f"a robot named {body.name!r} already exists")
        robot.name = body.name
    if body.bridge_url is not None:
        robot.bridge_url = body.bridge_url
    if body.description is not None:
        robot.description = body.description
    db.commit()
    return robot


@router.post("/robots/{robot_id}/credentials", response_model=RobotCredentials)
def rotate_credentials(robot_id: ItemId, _: AdminUser, db: SessionDep) -> RobotCredentials:
    """Issue a new MAC secret and robot token (admin); the old ones stop working at once."""
    robot: Robot = get_or_404(db, Robot, robot_id, "robot")
    token = new_token()
    robot.secret = secrets.token_urlsafe(24)[:32]
    robot.token_hash = token_digest(token)
    db.commit()
    return _credentials(robot, token)


@router.get("/robot/session", response_model=SessionOut, tags=["robots"])
def current_robot_session(robot: CurrentRobot, db: SessionDep, settings: SettingsDep) -> SessionOut:
    """For bridges (robot token): the session live on this robot now, or 404 when none is."""
    session = db.scalar(select(RobotSession).where(RobotSession.robot_id == robot.id,
                                                   RobotSession.status == SessionStatus.live))
    if session is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session is live on robot {robot.id}")
    return session_out(db, session, settings)


@router.get("/robot/grants/{rand}", response_model=SessionOut, tags=["robots"])
def grant_session(rand: Annotated[str, Path(min_length=1, max_length=64)], robot: CurrentRobot,
                  db: SessionDep, settings: SettingsDep) -> SessionOut:
    """For bridges (robot token): the session behind MAC fields this backend issued for this robot,
    found by their `rand` (is it still live?). 404 when this backend never issued them."""
    grant = db.get(SessionGrant, rand)
    if grant is None or grant.robot_id != robot.id:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "this backend issued no such MAC for this robot")
    session: RobotSession = get_or_404(db, RobotSession, grant.session_id, "session")
    return session_out(db, session, settings)


@router.post("/robot/grants/watch", response_model=GrantWatchOut, tags=["robots"])
async def watch_grants(body: GrantWatchIn, robot: CurrentRobot, db: SessionDep, request: Request) -> GrantWatchOut:
    """For bridges (robot token), held open: the state of each MAC given by its `rand` (`live`, `ended`,
    `unknown`), answered as soon as one of them is not live (a participant or researcher ended the
    session), else after `wait_s` seconds with all live. The bridge sends the MACs of its connected
    clients and asks again at once, so the end of a session reaches it within moments, from any API
    process, and a bridge that reconnects after a restart learns what it missed from its first answer."""
    robot_id = robot.id
    await run_in_threadpool(db.close)  # the wait reads with sessions of its own; hold no connection meanwhile
    changes = getattr(request.app.state, "session_changes", None)
    if changes is None:  # made on first use: only backends with bridges need the feed's listener
        changes = request.app.state.session_changes = SessionChanges(request.app.state.settings.sqlalchemy_url)
    if not body.rands:
        return GrantWatchOut(grants=[])
    states = await wait_for_change(request.app.state.sessionmaker, changes, robot_id, body.rands, body.wait_s,
                                   request.is_disconnected)
    return GrantWatchOut(grants=states)


@router.post("/robot/heartbeat", response_model=Message, tags=["robots"])
def heartbeat(body: HeartbeatIn, robot: CurrentRobot, db: SessionDep) -> Message:
    """For bridges (robot token), every few seconds: the simulation rate, the grasp records waiting in
    the spool and the connected clients, shown on the robot health page."""
    robot.last_heartbeat_at = utcnow()
    robot.sim_rate_hz = body.sim_rate_hz
    robot.spooled_records = body.spooled_records
    robot.connected_clients = body.connected_clients
    db.commit()
    return Message(detail=f"heartbeat of robot {robot.id} recorded")
