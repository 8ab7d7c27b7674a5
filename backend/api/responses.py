"""JSON responses that hot read routes build themselves.

FastAPI validates what a route returns against its ``response_model``: a second validation and
serialisation of a model the route has just built (and, for a sync route, one more trip to a worker
thread). A route that returns a ``Response`` skips that, and an answer serialised once can be kept and
sent again as bytes (``backend.services.study_views``). The route keeps its ``response_model`` in the
decorator, so the OpenAPI schema (and the typed client generated from it) stays the same. Use it only
where the model is built and validated in the route already.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from fastapi import Response
from pydantic import BaseModel, TypeAdapter


@lru_cache(maxsize=64)
def _list_adapter(model: type[BaseModel]) -> TypeAdapter[list[Any]]:
    return TypeAdapter(list[model])  # type: ignore[valid-type]


def list_json(model: type[BaseModel], items: list[Any]) -> bytes:
    """A list of validated ``model`` instances as JSON."""
    return _list_adapter(model).dump_json(items)


def json_response(body: bytes, status_code: int = 200) -> Response:
    """JSON already serialised (``list_json``, ``model_dump_json``) as the response."""
    return Response(body, status_code=status_code, media_type="application/json")
