"""Robots (admin): where each bridge listens, its shared MAC secret and its token."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, status
from sqlalchemy import select

from backend.api.deps import AdminUser, CurrentRobot, ItemId, ResearcherUser, SessionDep, get_or_404
from backend.core.security import new_token, token_digest
from backend.models import Robot, RobotSession, SessionGrant, SessionStatus
from backend.schemas import RobotCredentials, RobotIn, RobotOut, RobotUpdate, SessionOut

router = APIRouter(tags=["robots"])


def _credentials(robot: Robot, token: str) -> RobotCredentials:
    return RobotCredentials(**RobotOut.model_validate(robot).model_dump(), secret=robot.secret, token=token)


@router.get("/robots", response_model=list[RobotOut])
def list_robots(_: ResearcherUser, db: SessionDep) -> list[Robot]:
    """Registered robots (researcher or admin). Secrets are never listed."""
    return list(db.scalars(select(Robot).order_by(Robot.id)))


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
def current_robot_session(robot: CurrentRobot, db: SessionDep) -> RobotSession:
    """For bridges (robot token): the session live on this robot now, or 404 when none is."""
    session = db.scalar(select(RobotSession).where(RobotSession.robot_id == robot.id,
                                                   RobotSession.status == SessionStatus.live))
    if session is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session is live on robot {robot.id}")
    return session


@router.get("/robot/grants/{rand}", response_model=SessionOut, tags=["robots"])
def grant_session(rand: Annotated[str, Path(min_length=1, max_length=64)], robot: CurrentRobot,
                  db: SessionDep) -> RobotSession:
    """For bridges (robot token): the session behind MAC fields this backend issued for this robot,
    found by their `rand` (is it still live?). 404 when this backend never issued them."""
    grant = db.get(SessionGrant, rand)
    if grant is None or grant.robot_id != robot.id:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "this backend issued no such MAC for this robot")
    return db.get(RobotSession, grant.session_id)
