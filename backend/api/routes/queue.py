"""On-the-fly participation: join a study's live queue, watch your position, begin when called."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator

import anyio
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import StreamingResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.api import access, guards
from backend.api.deps import (
    CurrentUser,
    ItemId,
    ResearcherUser,
    SessionDep,
    SettingsDep,
    get_or_404,
    release_request_capacity,
)
from backend.core.config import Settings
from backend.models import Appointment, QueueEntry, QueueStatus, Study, User
from backend.schemas import AppointmentOut, Message, QueueOut
from backend.services import scheduling

router = APIRouter(tags=["queue"])

ACTIVE = (QueueStatus.waiting, QueueStatus.ready)

# Every open queue stream polls once a second; this many polls at a time (and so this many database
# connections, part of the pool's reserve outside the admission limit) whatever the number of streams.
STREAM_POLL_THREADS = anyio.CapacityLimiter(4)


def queue_state(db: Session, entry: QueueEntry, study: Study, settings: Settings) -> QueueOut:
    position = scheduling.queue_position(db, entry)
    appointment = db.get(Appointment, entry.appointment_id) if entry.appointment_id else None
    return QueueOut(
        study_id=entry.study_id,
        status=entry.status,
        position=position,
        estimated_wait_seconds=(scheduling.estimated_wait_seconds(db, study, position, settings)
                                if position is not None else None),
        appointment=AppointmentOut.model_validate(appointment) if appointment and entry.status == QueueStatus.ready else None,
        offer_expires_at=entry.offer_expires_at if entry.status == QueueStatus.ready else None,
        note=entry.note,
    )


def _latest_entry(db: Session, study_id: int, user: User) -> QueueEntry | None:
    return db.scalar(select(QueueEntry).where(QueueEntry.study_id == study_id, QueueEntry.user_id == user.id)
                     .order_by(QueueEntry.id.desc()).limit(1))


@router.post("/studies/{study_id}/join", response_model=QueueOut, dependencies=[guards.StudyVisible])
def join(study_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> QueueOut:
    """Join an on-the-fly study. If a robot is free now you get a slot at once (`status: ready`, begin it
    within the offer time); otherwise you wait in line with your position and an estimated wait."""
    study: Study = get_or_404(db, Study, study_id, "study")
    entry = scheduling.join_queue(db, study, user, settings)
    db.commit()
    return queue_state(db, entry, study, settings)


@router.get("/studies/{study_id}/queue/me", response_model=QueueOut)
def my_place(study_id: ItemId, user: CurrentUser, db: SessionDep, settings: SettingsDep) -> QueueOut:
    """Your latest place in this study's queue."""
    study: Study = get_or_404(db, Study, study_id, "study")
    scheduling.dispatch_queue(db, study, settings)
    db.commit()
    entry = _latest_entry(db, study_id, user)
    if entry is None:
        raise HTTPException(404, f"you have not joined study {study_id}'s queue")
    return queue_state(db, entry, study, settings)


@router.delete("/studies/{study_id}/queue/me", response_model=Message)
def leave(study_id: ItemId, user: CurrentUser, db: SessionDep) -> Message:
    """Leave the queue (also gives back a robot offered to you and not yet begun)."""
    entry = _latest_entry(db, study_id, user)
    if entry is None or entry.status not in ACTIVE:
        raise HTTPException(404, f"you are not waiting in study {study_id}'s queue")
    scheduling.leave_queue(db, entry)
    db.commit()
    return Message(detail="left the queue")


@router.get("/studies/{study_id}/queue", response_model=list[QueueOut])
def whole_queue(study_id: ItemId, user: ResearcherUser, db: SessionDep, settings: SettingsDep) -> list[QueueOut]:
    """Everyone waiting or called in this study, in order (the study's owner, members, admins)."""
    study = access.require_study_access(db, user, study_id)
    entries = db.scalars(select(QueueEntry).where(QueueEntry.study_id == study_id, QueueEntry.status.in_(ACTIVE))
                         .order_by(QueueEntry.id))
    return [queue_state(db, e, study, settings) for e in entries]


@router.get("/studies/{study_id}/queue/events", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}}, "description": "Server-sent `queue` events"}})
async def queue_events(study_id: ItemId, request: Request, user: CurrentUser, db: SessionDep,
                       settings: SettingsDep) -> StreamingResponse:
    """Server-sent events: a `queue` event with your QueueOut whenever it changes (and a comment every
    15 s to keep proxies open). The stream closes once your session starts or you leave."""
    study: Study = get_or_404(db, Study, study_id, "study")
    if _latest_entry(db, study_id, user) is None:
        raise HTTPException(404, f"you have not joined study {study_id}'s queue")
    make_session = request.app.state.sessionmaker
    user_id = user.id
    # The stream lasts minutes: its own connection and admission place go back now, and each poll
    # takes a connection for a moment on the streams' few threads.
    await release_request_capacity(request, db)

    def poll_state() -> dict | None:
        with make_session() as poll:
            fresh_study = poll.get(Study, study.id)
            scheduling.dispatch_queue(poll, fresh_study, settings)
            poll.commit()
            entry = _latest_entry(poll, study_id, poll.get(User, user_id))
            return queue_state(poll, entry, fresh_study, settings).model_dump(mode="json") if entry else None

    async def stream() -> AsyncIterator[str]:
        last = None
        idle = 0.0
        while not await request.is_disconnected():
            # blocking DB work off the event loop, on threads of the streams' own
            state = await anyio.to_thread.run_sync(poll_state, limiter=STREAM_POLL_THREADS)
            if state is None:
                return
            # The wait estimate ticks down every second; only push when something a person sees changed.
            shown = {k: v for k, v in state.items() if k != "estimated_wait_seconds"}
            wait = state["estimated_wait_seconds"]
            if shown != last or (wait is not None and idle >= 10):
                yield f"event: queue\ndata: {json.dumps(state)}\n\n"
                last, idle = shown, 0.0
            elif idle >= 15:
                yield ": keep-alive\n\n"
                idle = 0.0
            if state["status"] not in ("waiting", "ready"):
                return
            await asyncio.sleep(1.0)
            idle += 1.0

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
