"""JSON responses that hot read routes build themselves.

FastAPI validates what a route returns against its ``response_model`` and, for a sync route, does that
on the thread pool: one more trip to a worker thread per request, and a second validation of a model
the route has just built. A route that returns a ``Response`` skips both; it keeps its
``response_model`` in the decorator, so the OpenAPI schema (and the typed client generated from it)
stays the same. Use it only where the model is built and validated in the route already.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from fastapi import Response
from pydantic import BaseModel, TypeAdapter


@lru_cache(maxsize=64)
def _list_adapter(model: type[BaseModel]) -> TypeAdapter[list[Any]]:
    return TypeAdapter(list[model])  # type: ignore[valid-type]


def model_response(item: BaseModel, status_code: int = 200) -> Response:
    """One validated model as the response body."""
    return Response(item.model_dump_json(), status_code=status_code, media_type="application/json")


def list_response(model: type[BaseModel], items: list[Any], status_code: int = 200) -> Response:
    """A list of validated ``model`` instances as the response body."""
    return Response(_list_adapter(model).dump_json(items), status_code=status_code, media_type="application/json")
