"""The one error type services raise; routes turn it into a JSON 4xx."""

from __future__ import annotations


class ServiceError(Exception):
    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail


def not_found(what: str, item_id: int) -> ServiceError:
    return ServiceError(404, f"{what} {item_id} not found")


def conflict(detail: str) -> ServiceError:
    return ServiceError(409, detail)


def forbidden(detail: str) -> ServiceError:
    return ServiceError(403, detail)
