"""Content-addressed blob store for point clouds: every file is named by its sha256, written atomically."""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
from pathlib import Path

log = logging.getLogger(__name__)


class BlobCorrupt(Exception):
    """A stored blob no longer matches its sha256."""


def atomic_write(path: Path, data: bytes, durable: bool = False) -> None:
    """Write ``data`` to ``path`` through a temp file in the same folder and a rename, so a reader never
    sees a partial file; ``durable`` also fsyncs it before the rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".incoming-")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            if durable:
                handle.flush()
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class BlobStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path_for(self, sha256: str) -> Path:
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256[2:4] / sha256

    def put(self, data: bytes) -> str:
        """Store ``data`` and return its sha256. Idempotent: the same bytes land in the same file once."""
        digest = hashlib.sha256(data).hexdigest()
        path = self.path_for(digest)
        if path.exists():
            return digest
        atomic_write(path, data, durable=True)
        log.debug("stored blob %s (%d bytes)", digest, len(data))
        return digest

    def get(self, sha256: str, verify: bool = True) -> bytes:
        data = self.path_for(sha256).read_bytes()
        if verify and hashlib.sha256(data).hexdigest() != sha256:
            raise BlobCorrupt(f"blob {sha256} is corrupt on disk")
        return data

    def exists(self, sha256: str) -> bool:
        return self.path_for(sha256).exists()


class UploadStore:
    """Uploads kept only while a worker reads them (a recognition's cloud): one file per request,
    named by the request's id, deleted once it is answered whatever the answer. Nothing else refers
    to them, so ``sweep`` may remove any left behind by a process that died while waiting."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path_for(self, key: str) -> Path:
        if not (0 < len(key) <= 64) or any(c not in "0123456789abcdef-" for c in key):
            raise ValueError(f"not an upload key: {key!r}")
        return self.root / key

    def put(self, key: str, data: bytes) -> None:
        atomic_write(self.path_for(key), data)

    def get(self, key: str, sha256: str | None = None) -> bytes:
        """The upload's bytes (FileNotFoundError once deleted); checked against ``sha256`` when given."""
        data = self.path_for(key).read_bytes()
        if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
            raise BlobCorrupt(f"upload {key} does not match its sha256")
        return data

    def delete(self, key: str) -> None:
        self.path_for(key).unlink(missing_ok=True)

    def keys(self) -> list[str]:
        return sorted(p.name for p in self.root.glob("*") if p.is_file() and not p.name.startswith("."))

    def sweep(self, older_than_s: float) -> int:
        """Delete uploads (and half-written files) older than ``older_than_s``; how many went."""
        if not self.root.is_dir():
            return 0
        cutoff, removed = time.time() - older_than_s, 0
        for path in self.root.iterdir():
            try:
                if path.is_file() and path.stat().st_mtime < cutoff:
                    path.unlink(missing_ok=True)
                    removed += 1
            except FileNotFoundError:  # deleted by its own request meanwhile
                continue
        if removed:
            log.info("removed %d uploads left behind in %s", removed, self.root)
        return removed
