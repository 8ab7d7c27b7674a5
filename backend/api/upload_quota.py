"""How much a guest account may upload in all: ``CROWDGRASP_GUEST_UPLOAD_MAX_BYTES``.

A guest account costs nothing to make, so what one may upload is bounded in total, refused uploads
included (each cost its transfer and its parsing). The tally is the account's row
(``users.uploaded_bytes``), charged by one conditional UPDATE, so it holds across API processes and
restarts; registered accounts are not bounded.
"""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from backend.core.config import Settings
from backend.core.units import in_words
from backend.models import User
from backend.services.errors import ServiceError


def over_quota(used: int, upload: int, limit: int) -> str | None:
    """Why an upload of ``upload`` bytes after ``used`` passes ``limit``, or None when it fits."""
    if used + upload <= limit:
        return None
    return (f"guest accounts may upload at most {in_words(limit)} of clouds in all; this one ({in_words(upload)}) "
            f"would bring yours to {in_words(used + upload)}. Register an account to upload more.")


def charge_upload(db: Session, user: User, n_bytes: int, settings: Settings) -> None:
    """Count a guest's upload against the limit (committed at once), or refuse it (403) saying the limit.
    Blocking: run it on a worker thread."""
    if not user.is_anonymous:
        return
    limit = settings.guest_upload_max_bytes
    charged = db.execute(update(User).where(User.id == user.id, User.uploaded_bytes + n_bytes <= limit)
                         .values(uploaded_bytes=User.uploaded_bytes + n_bytes)
                         .execution_options(synchronize_session=False))
    db.commit()
    if charged.rowcount == 0:  # type: ignore[attr-defined]
        used = db.scalar(select(User.uploaded_bytes).where(User.id == user.id)) or 0
        raise ServiceError(403, over_quota(used, n_bytes, limit) or "guest upload limit reached")
