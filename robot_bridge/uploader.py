"""Grasp records: spooled on disk at capture, posted to the backend until acknowledged, exactly once.

Each record is ``<key>.json`` (metadata and delivery state) plus ``<key>.pcd`` in the spool folder,
written atomically. The key is the Idempotency-Key, so a retry after a lost answer is harmless.
A record is deleted once the backend has it and no placement update is still owed.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

log = logging.getLogger(__name__)

GRASPS_PATH = "/api/v1/grasps"
RETRYABLE_4XX = (408, 429)
PATCHABLE_FIELDS = ("placement_section", "placement_hit", "raw_label")  # what a robot may change later
IDLE_RECHECK_S = 30.0  # a pass over the spool at least this often, even without a wake-up


def atomic_write(path: Path, data: bytes) -> None:
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(temporary, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)


@dataclass
class SpooledRecord:
    key: str
    metadata: dict[str, Any]
    ready: bool = False  # labelled (or given up waiting): may be posted
    closed: bool = False  # no more updates will come (placement known or abandoned)
    backend_id: Any = None
    patch: dict[str, Any] | None = None  # fields still to PATCH (placement, a late label)

    def to_json(self) -> bytes:
        return json.dumps(self.__dict__, indent=1).encode()


class GraspUploader:
    """Owns the spool folder and the delivery loop."""

    def __init__(self, spool_dir: Path, backend_url: str | None, robot_token: str | None, retry_initial_s: float = 1.0,
                 retry_max_s: float = 60.0, timeout_s: float = 15.0, transport: httpx.AsyncBaseTransport | None = None) -> None:
        self.spool_dir = spool_dir / "records"
        self.rejected_dir = spool_dir / "rejected"
        self.spool_dir.mkdir(parents=True, exist_ok=True)
        self.backend_url = backend_url.rstrip("/") if backend_url else None
        self.robot_token = robot_token
        self.retry_initial_s, self.retry_max_s, self.timeout_s = retry_initial_s, retry_max_s, timeout_s
        self.transport = transport
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.acknowledged: dict[str, Any] = {}  # key -> backend id, for this process's lifetime
        self._recover()

    # -- spool ------------------------------------------------------------------------------
    def _paths(self, key: str) -> tuple[Path, Path]:
        return self.spool_dir / f"{key}.json", self.spool_dir / f"{key}.pcd"

    def _recover(self) -> None:
        """Records left by an earlier run are complete as they are: post them."""
        for path in self.spool_dir.glob("*.json"):
            record = self._load(path.stem)
            if record is not None and not (record.ready and record.closed):
                record.ready = record.closed = True
                self._save(record)

    def _load(self, key: str) -> SpooledRecord | None:
        path, _ = self._paths(key)
        try:
            return SpooledRecord(**json.loads(path.read_bytes()))
        except (FileNotFoundError, ValueError, TypeError):
            return None

    def _save(self, record: SpooledRecord) -> None:
        atomic_write(self._paths(record.key)[0], record.to_json())

    def capture(self, metadata: dict[str, Any], cloud_pcd: bytes, key: str | None = None) -> str:
        """Spool a new record (cloud first, so a record file always has its cloud); returns its key."""
        key = key or str(uuid.uuid4())
        json_path, cloud_path = self._paths(key)
        atomic_write(cloud_path, cloud_pcd)
        self._save(SpooledRecord(key=key, metadata=metadata))
        log.info("grasp %s spooled (%d bytes of cloud)", key, len(cloud_pcd))
        return key

    def update(self, key: str, *, ready: bool | None = None, closed: bool | None = None, **fields: Any) -> None:
        """Change metadata fields; placement (or a late label) on an already posted record becomes a PATCH."""
        record = self._load(key)
        if record is None:
            log.warning("grasp %s: update for a record no longer spooled: %s", key, fields)
            return
        if record.backend_id is not None:
            later = {k: v for k, v in fields.items() if k in PATCHABLE_FIELDS}
            if later:
                record.patch = {**(record.patch or {}), **later}
        record.metadata.update(fields)
        if ready is not None:
            record.ready = ready
        if closed is not None:
            record.closed = closed
        self._save(record)
        self._wake.set()

    def pending(self) -> list[str]:
        return sorted(p.stem for p in self.spool_dir.glob("*.json"))

    # -- delivery ---------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="grasp-uploader")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    async def _run(self) -> None:
        if self.backend_url is None:
            log.warning("no backend URL: grasp records stay in %s", self.spool_dir)
            return
        delay = self.retry_initial_s
        headers = {"Authorization": f"Bearer {self.robot_token or ''}"}
        async with httpx.AsyncClient(base_url=self.backend_url, headers=headers, timeout=self.timeout_s,
                                     transport=self.transport) as http:
            while True:
                self._wake.clear()  # before the pass: an update during the pass wakes the next one
                try:
                    busy = await self._deliver_all(http)
                    delay = self.retry_initial_s
                except (httpx.TransportError, _Retry) as exc:
                    log.warning("backend unreachable or failing (%s); retrying in %.0f s", exc, delay)
                    await self._sleep(delay)
                    delay = min(delay * 2, self.retry_max_s)
                    continue
                if not busy:
                    await self._sleep(IDLE_RECHECK_S)

    async def _sleep(self, seconds: float | None) -> None:
        try:
            await asyncio.wait_for(self._wake.wait(), seconds)
        except TimeoutError:
            pass

    async def _deliver_all(self, http: httpx.AsyncClient) -> bool:
        """One pass over the spool; returns whether anything was sent."""
        sent = False
        for key in self.pending():
            record = self._load(key)
            if record is None or not record.ready:
                continue
            if record.backend_id is None:
                backend_id = await self._post(http, record)
                if backend_id is None:
                    continue  # rejected and moved aside
                # update() may have run during the request: merge into the record as it is now
                fresh = self._load(key) or record
                fresh.backend_id = backend_id
                changed = {k: fresh.metadata.get(k) for k in PATCHABLE_FIELDS
                           if fresh.metadata.get(k) != record.metadata.get(k)}
                fresh.patch = changed or None
                self._save(fresh)
                record, sent = fresh, True
            if record.patch:
                patch = dict(record.patch)
                await self._patch(http, record)
                fresh = self._load(key) or record
                fresh.patch = None if fresh.patch == patch else fresh.patch
                self._save(fresh)
                record, sent = fresh, True
                if record.patch:
                    continue  # a newer placement arrived meanwhile: next pass
            if record.closed:
                for path in self._paths(key):
                    path.unlink(missing_ok=True)
        return sent

    async def _post(self, http: httpx.AsyncClient, record: SpooledRecord) -> Any:
        cloud = self._paths(record.key)[1].read_bytes()
        response = await http.post(
            GRASPS_PATH,
            headers={"Idempotency-Key": record.key},
            data={"metadata": json.dumps(record.metadata)},
            files={"cloud": (f"{record.key}.pcd", cloud, "application/octet-stream")},
        )
        if response.status_code in (200, 201):
            backend_id = response.json()["id"]
            self.acknowledged[record.key] = backend_id
            log.info("grasp %s stored by the backend as %s (%d)", record.key, backend_id, response.status_code)
            return backend_id
        self._check_failure(response, record)
        return None

    async def _patch(self, http: httpx.AsyncClient, record: SpooledRecord) -> None:
        response = await http.patch(f"{GRASPS_PATH}/{record.backend_id}", json=record.patch)
        if response.status_code < 300:
            log.info("grasp %s placement sent: %s", record.key, record.patch)
            return
        self._check_failure(response, record, moving=False)

    def _check_failure(self, response: httpx.Response, record: SpooledRecord, moving: bool = True) -> None:
        if response.status_code >= 500 or response.status_code in RETRYABLE_4XX:
            raise _Retry(f"HTTP {response.status_code}")
        try:
            detail = response.json().get("detail")
        except ValueError:
            detail = response.text[:200]
        log.error("backend refused grasp %s: HTTP %d %s", record.key, response.status_code, detail)
        if moving:
            self.rejected_dir.mkdir(parents=True, exist_ok=True)
            for path in self._paths(record.key):
                if path.exists():
                    os.replace(path, self.rejected_dir / path.name)
            atomic_write(self.rejected_dir / f"{record.key}.error.json",
                         json.dumps({"status": response.status_code, "detail": detail}).encode())


class _Retry(Exception):
    """A 5xx, 408 or 429: try again later."""
