"""Users: who am I, and admin management of roles."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status
from sqlalchemy import func, or_, select

from backend.api.deps import AdminUser, CurrentUser, ItemId, SessionDep, get_or_404
from backend.models import Role, User
from backend.schemas import UserOut, UserPage, UserUpdate

router = APIRouter(prefix="/users", tags=["users"])


@router.get("/me", response_model=UserOut)
async def read_me(user: CurrentUser) -> User:
    """The logged-in account."""
    return user


@router.patch("/me", response_model=UserOut)
def update_me(body: UserUpdate, user: CurrentUser, db: SessionDep) -> User:
    """Change your own display name or mark the tutorial done. Roles and activation are admin-only."""
    if body.role is not None or body.is_active is not None:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "only an admin may change role or is_active")
    if body.display_name is not None:
        user.display_name = body.display_name
    if body.tutorial_done is not None:
        user.tutorial_done = body.tutorial_done
    db.commit()
    return user


@router.get("", response_model=UserPage)
def list_users(_: AdminUser, db: SessionDep, role: Role | None = None,
               q: Annotated[str | None, Query(max_length=320, description="Part of the email or display name (any case).")] = None,
               limit: Annotated[int, Query(ge=1, le=1000)] = 100,
               offset: Annotated[int, Query(ge=0, le=2_147_483_647)] = 0) -> UserPage:
    """Accounts, oldest first, paged (admin): `total` counts every match."""
    query = select(User)
    if role is not None:
        query = query.where(User.role == role)
    if q is not None and q.strip():
        needle = "%" + q.strip().lower().replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
        query = query.where(or_(func.lower(User.email).like(needle, escape="\\"),
                                func.lower(User.display_name).like(needle, escape="\\")))
    total = db.scalar(select(func.count()).select_from(query.subquery())) or 0
    items = list(db.scalars(query.order_by(User.id).limit(limit).offset(offset)))
    return UserPage(items=[UserOut.model_validate(u) for u in items], total=total, limit=limit, offset=offset)


@router.patch("/{user_id}", response_model=UserOut)
def update_user(user_id: ItemId, body: UserUpdate, admin: AdminUser, db: SessionDep) -> User:
    """Change a user's role, activation or name (admin). Admins cannot demote or deactivate themselves."""
    user: User = get_or_404(db, User, user_id, "user")
    if user.id == admin.id and ((body.role is not None and body.role != Role.admin) or body.is_active is False):
        raise HTTPException(status.HTTP_409_CONFLICT, "you cannot demote or deactivate your own admin account")
    for field in ("display_name", "role", "is_active", "tutorial_done"):
        value = getattr(body, field)
        if value is not None:
            setattr(user, field, value)
    db.commit()
    return user
