"""How much a guest account may upload in all: ``CROWDGRASP_GUEST_UPLOAD_MAX_BYTES``.

A guest account costs nothing to make, so what one may upload is bounded in total, refused uploads
included (each cost its transfer and its parsing). The tally is this API process's: it holds for the
life of the process, which outlives a guest's session in practice; registered accounts are not bounded.
"""

from __future__ import annotations

import threading

from fastapi import Request

from backend.core.config import Settings
from backend.core.units import in_words
from backend.models import User
from backend.services.errors import ServiceError

_lock = threading.Lock()


def over_quota(used: int, upload: int, limit: int) -> str | None:
    """Why an upload of ``upload`` bytes after ``used`` passes ``limit``, or None when it fits."""
    if used + upload <= limit:
        return None
    return (f"guest accounts may upload at most {in_words(limit)} of clouds in all; this one ({in_words(upload)}) "
            f"would bring yours to {in_words(used + upload)}. Register an account to upload more.")


def charge_upload(request: Request, user: User, n_bytes: int, settings: Settings) -> None:
    """Count a guest's upload against the limit, or refuse it (403) saying the limit."""
    if not user.is_anonymous:
        return
    state = request.app.state
    with _lock:
        tally: dict[int, int] = getattr(state, "guest_upload_bytes", None) or {}
        state.guest_upload_bytes = tally
        used = tally.get(user.id, 0)
        reason = over_quota(used, n_bytes, settings.guest_upload_max_bytes)
        if reason is not None:
            raise ServiceError(403, reason)
        tally[user.id] = used + n_bytes
