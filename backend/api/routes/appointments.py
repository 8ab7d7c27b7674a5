"""Booking slots, cancelling, and beginning a session (which hands out robot access)."""

from __future__ import annotations

from fastapi import APIRouter, Request, status
from sqlalchemy import select

from backend.api import access
from backend.api.deps import CurrentUser, ItemId, SessionDep, SettingsDep, get_or_404, is_staff
from backend.api.routes.auth import client_ip
from backend.models import Appointment, Condition, Robot, Slot
from backend.schemas import AppointmentOut, MacOut, Message, SessionStartOut
from backend.services import scheduling, sessions

router = APIRouter(tags=["booking"])


def _own_appointment(db: SessionDep, appointment_id: int, user: CurrentUser, staff_ok: bool) -> Appointment:
    appointment: Appointment = get_or_404(db, Appointment, appointment_id, "appointment")
    if appointment.user_id != user.id:
        if not (staff_ok and is_staff(user)):
            raise access.not_found(f"appointment {appointment_id}")
        access.require_row_access(db, user, appointment.study_id, f"appointment {appointment_id}")
    return appointment


@router.post("/slots/{slot_id}/book", response_model=AppointmentOut, status_code=status.HTTP_201_CREATED)
def book(slot_id: ItemId, user: CurrentUser, db: SessionDep) -> Appointment:
    """Book a future slot for yourself. One open booking per study; none again in a non-repeatable
    study once you took part; a booked, started or past slot is refused (409)."""
    slot: Slot = get_or_404(db, Slot, slot_id, "slot")
    if is_staff(user) and not access.can_access_study(db, user, slot.study_id):
        raise access.not_found(f"slot {slot_id}")  # another researcher's study: as if it did not exist
    appointment = scheduling.book_slot(db, slot, user)
    db.commit()
    return appointment


@router.get("/appointments", response_model=list[AppointmentOut])
def list_appointments(user: CurrentUser, db: SessionDep, study_id: ItemId | None = None,
                      all_users: bool = False) -> list[Appointment]:
    """Your appointments; researchers may pass `all_users=true` (with `study_id`) to see everyone's in
    their studies (admins: all)."""
    query = select(Appointment).order_by(Appointment.id.desc())
    if all_users and is_staff(user):
        query = query.where(access.visible_study_clause(Appointment.study_id, user, include_unowned=False))
    else:
        query = query.where(Appointment.user_id == user.id)
    if study_id is not None:
        query = query.where(Appointment.study_id == study_id)
    return list(db.scalars(query.limit(500)))


@router.get("/appointments/{appointment_id}", response_model=AppointmentOut)
def read_appointment(appointment_id: ItemId, user: CurrentUser, db: SessionDep) -> Appointment:
    """One appointment (its owner, or staff of its study)."""
    return _own_appointment(db, appointment_id, user, staff_ok=True)


@router.delete("/appointments/{appointment_id}", response_model=Message)
def cancel(appointment_id: ItemId, user: CurrentUser, db: SessionDep) -> Message:
    """Cancel a booked (not yet begun) appointment: its owner, or staff of its study. The slot becomes free."""
    appointment = _own_appointment(db, appointment_id, user, staff_ok=True)
    scheduling.cancel_appointment(db, appointment)
    db.commit()
    return Message(detail=f"appointment {appointment_id} cancelled")


@router.post("/appointments/{appointment_id}/begin", response_model=SessionStartOut)
def begin(appointment_id: ItemId, request: Request, user: CurrentUser, db: SessionDep,
          settings: SettingsDep) -> SessionStartOut:
    """Begin (or rejoin) your session: only the appointment's owner, only inside its slot.

    Returns the robot's WebSocket URL and rosauth MAC fields (`end` = the slot's end). Calling it again
    during the session returns fresh MAC fields (for reconnects)."""
    appointment = _own_appointment(db, appointment_id, user, staff_ok=False)
    session = sessions.begin(db, appointment, user, settings)
    condition: Condition = db.get(Condition, session.condition_id)  # type: ignore[assignment]
    robot: Robot = db.get(Robot, session.robot_id)  # type: ignore[assignment]
    mac = sessions.session_mac(db, session, robot, client_ip(request), "control", settings)
    db.commit()
    return SessionStartOut(session_id=session.id, robot_url=robot.bridge_url, robot_id=robot.id,
                           interface=condition.interface, auth=MacOut(**mac.as_dict()), ends_at=session.ends_at)
