"""JSON responses that hot read routes build themselves.

FastAPI validates what a route returns against its ``response_model``: a second validation and
serialisation of a model the route has just built (and, for a sync route, one more trip to a worker
thread). A route that returns a ``Response`` skips that, and an answer serialised once can be kept and
sent again as bytes (``backend.services.study_views``). The route keeps its ``response_model`` in the
decorator, so the OpenAPI schema (and the typed client generated from it) stays the same. Use it only
where the model is built and validated in the route already.
"""

from __future__ import annotations

import re
from functools import lru_cache
from typing import Any
from urllib.parse import quote

from fastapi import Response
from pydantic import BaseModel, TypeAdapter

# what may stand in a quoted filename= (RFC 6266's ASCII fallback) without escaping
_SAFE_FILENAME = re.compile(r"[^A-Za-z0-9._-]+")


@lru_cache(maxsize=64)
def _list_adapter(model: type[BaseModel]) -> TypeAdapter[list[Any]]:
    return TypeAdapter(list[model])  # type: ignore[valid-type]


def list_json(model: type[BaseModel], items: list[Any]) -> bytes:
    """A list of validated ``model`` instances as JSON."""
    return _list_adapter(model).dump_json(items)


def json_response(body: bytes, status_code: int = 200) -> Response:
    """JSON already serialised (``list_json``, ``model_dump_json``) as the response."""
    return Response(body, status_code=status_code, media_type="application/json")


def attachment(filename: str, fallback: str | None = None) -> str:
    """A ``Content-Disposition: attachment`` value that no name can break (RFC 6266, RFC 5987).

    ``filename=`` carries an ASCII name made only of safe characters (``fallback``, built from ids,
    else ``filename`` with everything else replaced by ``_``), so a quote or a semicolon in a crowd
    label can neither end the value nor add a second filename; ``filename*=UTF-8''…`` carries the full
    name percent-encoded for browsers that read it (all current ones)."""
    ascii_name = _SAFE_FILENAME.sub("_", fallback or filename).strip("._") or "download"
    value = f'attachment; filename="{ascii_name}"'
    if filename != ascii_name:
        value += f"; filename*=UTF-8''{quote(filename, safe='')}"
    return value
