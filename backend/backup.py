"""Backups of one install: its database and its blob store in one archive, and their verified restore.

An archive (``tar.gz``) holds ``manifest.json`` first, then the database (``database/crowdgrasp.db``,
a SQLite online-backup copy, or ``database/crowdgrasp.pgdump``, pg_dump's custom format) and every
blob (``blobs/ab/cd/abcd…``, named by its sha256 as in the store). The manifest records the format
version, the row count of every table, the migration revision, each blob's size (its name is its
checksum) and the blobs the database refers to.

Both are consistent while the server runs: SQLite's backup API copies one snapshot; on PostgreSQL the
counts are read in a repeatable-read transaction whose snapshot pg_dump then dumps. Blobs are never
changed or deleted once written, so every blob the snapshot refers to is already in the store.

Restore checks everything before anything becomes visible: blobs and the database are unpacked into
a folder beside the target, every checksum and count is compared with the manifest, and only then is
the folder renamed into place. On PostgreSQL, the dump, the count checks and the commit are one
transaction (psql --single-transaction), so a failed restore leaves the database as it was.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import shutil
import sqlite3
import subprocess
import tarfile
import tempfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from sqlalchemy.engine import URL, make_url

from backend.core.config import Settings
from backend.core.db import Base
from backend.models import Grasp  # noqa: F401 - the models fill Base.metadata, which names the blob columns

log = logging.getLogger(__name__)

FORMAT = "crowdgrasp-backup"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SQLITE_MEMBER = "database/crowdgrasp.db"
POSTGRES_MEMBER = "database/crowdgrasp.pgdump"
BLOB_PREFIX = "blobs/"
SQLITE_FILE = "crowdgrasp.db"  # the data dir's default database (Settings.sqlalchemy_url)

_SHA256 = re.compile(r"[0-9a-f]{64}")
_CHUNK = 1 << 20

Progress = Callable[[str], None]


class BackupError(Exception):
    """A backup or restore that cannot go on; the message says what and why."""


def _quiet(_: str) -> None:
    pass


# --- what refers to blobs ------------------------------------------------------------------------

def blob_columns() -> list[tuple[str, str]]:
    """Every (table, column) holding a blob's sha256: the columns named ``*sha256``."""
    return sorted((table.name, column.name) for table in Base.metadata.sorted_tables for column in table.columns
                  if column.name.endswith("sha256"))


def _referenced_sql(existing: set[str], quote: Callable[[str], str]) -> list[str]:
    return [f"SELECT DISTINCT {quote(column)} FROM {quote(table)} WHERE {quote(column)} IS NOT NULL"
            for table, column in blob_columns() if table in existing]


# --- the blob store ------------------------------------------------------------------------------

def _sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _stored_blobs(root: Path) -> Iterator[tuple[str, Path]]:
    """Every blob file of the store, by name (``ab/cd/abcd…``), skipping files being written."""
    if not root.is_dir():
        return
    for path in sorted(root.glob("??/??/*")):
        name = path.name
        if name.startswith(".incoming-"):
            continue
        if not (_SHA256.fullmatch(name) and path.parent.name == name[2:4] and path.parent.parent.name == name[:2]):
            log.warning("backup: %s is not a blob of the store (name is not its sha256); left out", path)
            continue
        yield name, path


def _blob_member(sha256: str) -> str:
    return f"{BLOB_PREFIX}{sha256[:2]}/{sha256[2:4]}/{sha256}"


# --- database snapshots --------------------------------------------------------------------------

@dataclass
class _Snapshot:
    kind: str  # "sqlite" or "postgresql"
    file: Path
    tables: dict[str, int]
    revision: str | None
    referenced: set[str]
    schema: str | None = None


def _sqlite_path(url: str) -> Path:
    database = make_url(url).database
    if not database or database == ":memory:":
        raise BackupError(f"the database URL names no SQLite file: {make_url(url).render_as_string()}")
    return Path(database)


def _sqlite_facts(path: Path) -> tuple[dict[str, int], str | None, set[str]]:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        names = [row[0] for row in conn.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name")]
        tables = {name: int(conn.execute(f'SELECT COUNT(*) FROM "{name}"').fetchone()[0]) for name in names}
        revision = _revision(conn.execute("SELECT version_num FROM alembic_version").fetchall()) \
            if "alembic_version" in tables else None
        referenced = {row[0] for sql in _referenced_sql(set(names), lambda n: f'"{n}"') for row in conn.execute(sql)}
    finally:
        conn.close()
    return tables, revision, referenced


def _revision(rows: list[Any]) -> str | None:
    return ",".join(sorted(str(row[0]) for row in rows)) or None


def _snapshot_sqlite(url: str, scratch: Path) -> _Snapshot:
    source = _sqlite_path(url)
    if not source.is_file():
        raise BackupError(f"the SQLite database {source} does not exist")
    copy = scratch / "crowdgrasp.db"
    src = sqlite3.connect(str(source), timeout=30)
    dst = sqlite3.connect(str(copy))
    try:
        # one step (pages=-1): a single consistent snapshot; WAL lets the server keep writing meanwhile
        src.backup(dst, pages=-1)
        dst.execute("PRAGMA journal_mode=DELETE")  # a self-contained file: no -wal beside it
    finally:
        dst.close()
        src.close()
    tables, revision, referenced = _sqlite_facts(copy)
    return _Snapshot("sqlite", copy, tables, revision, referenced)


def _libpq(url: str) -> tuple[str, dict[str, str]]:
    """A libpq conninfo without the password, and the environment that carries it (never on a command line)."""
    from psycopg.conninfo import make_conninfo

    parsed: URL = make_url(url)
    params: dict[str, Any] = {k: v for k, v in {"host": parsed.host, "port": parsed.port, "user": parsed.username,
                                                "dbname": parsed.database}.items() if v is not None}
    params.update({k: v for k, v in parsed.query.items() if isinstance(v, str)})
    env = {**os.environ}
    if parsed.password:
        env["PGPASSWORD"] = str(parsed.password)
    return make_conninfo(**params), env


def _tool(name: str) -> str:
    found = shutil.which(name)
    if not found:
        raise BackupError(f"PostgreSQL backups need {name} (Debian: apt-get install postgresql-client, "
                          "of the server's major version or newer), and it is not on PATH")
    return found


def _snapshot_postgres(url: str, scratch: Path) -> _Snapshot:
    import psycopg

    pg_dump = _tool("pg_dump")
    conninfo, env = _libpq(url)
    dump = scratch / "crowdgrasp.pgdump"
    try:
        conn = psycopg.connect(conninfo, password=env.get("PGPASSWORD"), connect_timeout=10)
    except psycopg.OperationalError as exc:
        raise BackupError(f"cannot connect to the database: {exc}") from exc
    try:
        conn.isolation_level = psycopg.IsolationLevel.REPEATABLE_READ
        conn.read_only = True
        with conn.transaction():
            snapshot = conn.execute("SELECT pg_export_snapshot()").fetchone()[0]  # type: ignore[index]
            schema = conn.execute("SELECT current_schema()").fetchone()[0]  # type: ignore[index]
            names = [row[0] for row in conn.execute(
                "SELECT tablename FROM pg_tables WHERE schemaname = current_schema() ORDER BY tablename")]

            def quote(name: str) -> str:
                return '"' + name.replace('"', '""') + '"'

            tables = {name: int(conn.execute(f"SELECT COUNT(*) FROM {quote(name)}").fetchone()[0])  # type: ignore[index]
                      for name in names}
            revision = _revision(conn.execute("SELECT version_num FROM alembic_version").fetchall()) \
                if "alembic_version" in tables else None
            referenced = {row[0] for sql in _referenced_sql(set(names), quote) for row in conn.execute(sql)}
            # pg_dump reads the very snapshot the counts came from, while this transaction stays open
            result = subprocess.run([pg_dump, "--format=custom", "--no-owner", "--no-privileges",
                                     f"--snapshot={snapshot}", f"--file={dump}", f"--dbname={conninfo}"],
                                    env=env, capture_output=True, text=True, check=False)
            if result.returncode != 0:
                raise BackupError(f"pg_dump failed (exit {result.returncode}): {result.stderr.strip()[-2000:]}")
    finally:
        conn.close()
    return _Snapshot("postgresql", dump, tables, revision, referenced, schema)


# --- create --------------------------------------------------------------------------------------

def default_archive_name(now: datetime | None = None) -> str:
    return f"crowdgrasp-backup-{(now or datetime.now(UTC)):%Y%m%dT%H%M%SZ}.tar.gz"


def create_backup(settings: Settings, out: Path, progress: Progress = _quiet) -> tuple[Path, dict[str, Any]]:
    """Write one archive of the database and the blob store to ``out`` (a folder: a timestamped file
    inside it); returns its path and manifest. The archive appears whole or not at all."""
    out = out / default_archive_name() if out.is_dir() else out
    if not out.parent.is_dir():
        raise BackupError(f"--out: the folder {out.parent} does not exist")
    with tempfile.TemporaryDirectory(prefix=".crowdgrasp-backup-", dir=out.parent) as scratch_name:
        scratch = Path(scratch_name)
        progress("snapshotting the database")
        snapshot = _snapshot_sqlite(settings.sqlalchemy_url, scratch) if settings.is_sqlite \
            else _snapshot_postgres(settings.sqlalchemy_url, scratch)
        progress(f"checking the blob store {settings.blob_root}")
        blobs: dict[str, int] = {}
        for name, path in _stored_blobs(settings.blob_root):
            if _sha256_of(path) != name:
                raise BackupError(f"blob {path} is corrupt (its bytes no longer hash to its name); "
                                  "restore it from an earlier backup before backing up")
            blobs[name] = path.stat().st_size
        missing = sorted(snapshot.referenced - set(blobs))
        for sha in missing:
            log.warning("backup: the database refers to blob %s, which is not in the store %s", sha, settings.blob_root)
        member = SQLITE_MEMBER if snapshot.kind == "sqlite" else POSTGRES_MEMBER
        manifest: dict[str, Any] = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "created_at": datetime.now(UTC).isoformat(), "crowdgrasp_version": _version(),
            "database": {"kind": snapshot.kind, "member": member,
                         "sha256": _sha256_of(snapshot.file), "bytes": snapshot.file.stat().st_size,
                         "revision": snapshot.revision, "schema": snapshot.schema, "tables": snapshot.tables},
            "blobs": {"count": len(blobs), "bytes": sum(blobs.values()), "files": blobs},
            "referenced_blobs": sorted(snapshot.referenced),
            "missing_blobs": missing,
        }
        partial = scratch / "archive.tar.gz"
        progress(f"writing {len(blobs)} blobs and the database to the archive")
        with tarfile.open(partial, "w:gz", compresslevel=1) as tar:
            body = json.dumps(manifest, indent=1, sort_keys=True).encode()
            info = tarfile.TarInfo(MANIFEST)
            info.size, info.mtime, info.mode = len(body), int(datetime.now(UTC).timestamp()), 0o600
            tar.addfile(info, io.BytesIO(body))
            tar.add(snapshot.file, arcname=member, recursive=False)
            for name in blobs:
                tar.add(settings.blob_root / name[:2] / name[2:4] / name, arcname=_blob_member(name), recursive=False)
        with partial.open("rb") as handle:
            os.fsync(handle.fileno())
        partial.chmod(0o600)  # it holds password hashes and robot secrets
        os.replace(partial, out)
    log.info("backup %s: %d tables, %d rows, %d blobs (%d bytes)", out, len(snapshot.tables),
             sum(snapshot.tables.values()), len(blobs), sum(blobs.values()))
    return out, manifest


def _version() -> str:
    try:
        return metadata.version("crowdgrasp")
    except metadata.PackageNotFoundError:
        return "unknown"


# --- restore -------------------------------------------------------------------------------------

def read_manifest(tar: tarfile.TarFile, archive: Path) -> dict[str, Any]:
    first = tar.next()
    if first is None or first.name != MANIFEST or not first.isfile():
        raise BackupError(f"{archive}: not a CrowdGrasp backup (its first member is not {MANIFEST})")
    handle = tar.extractfile(first)
    assert handle is not None
    try:
        manifest = json.loads(handle.read())
    except ValueError as exc:
        raise BackupError(f"{archive}: {MANIFEST} is not JSON: {exc}") from exc
    if manifest.get("format") != FORMAT:
        raise BackupError(f"{archive}: not a CrowdGrasp backup (format {manifest.get('format')!r})")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise BackupError(f"{archive}: backup format version {manifest.get('format_version')}; this release "
                          f"reads version {FORMAT_VERSION}")
    return manifest


def _is_empty_dir(path: Path) -> bool:
    return not path.exists() or (path.is_dir() and not any(path.iterdir()))


def _postgres_tables(url: str) -> list[str]:
    import psycopg

    conninfo, env = _libpq(url)
    try:
        with psycopg.connect(conninfo, password=env.get("PGPASSWORD"), connect_timeout=10) as conn:
            return [row[0] for row in conn.execute(
                "SELECT tablename FROM pg_tables WHERE schemaname = current_schema() ORDER BY tablename")]
    except psycopg.OperationalError as exc:
        raise BackupError(f"--database-url: cannot connect: {exc}") from exc


def _unpack(tar: tarfile.TarFile, manifest: dict[str, Any], staging: Path, scratch: Path, archive: Path,
            progress: Progress) -> Path:
    """Write every blob into staging/blobs and the database file into scratch, checking each against
    the manifest as it comes; returns the database file."""
    expected_blobs: dict[str, int] = manifest["blobs"]["files"]
    database = manifest["database"]
    seen: set[str] = set()
    db_file: Path | None = None
    for member in tar:
        name = member.name
        if name == MANIFEST:  # read first, by read_manifest
            continue
        if not member.isfile():
            raise BackupError(f"{archive}: member {name!r} is not a plain file")
        if name == database["member"]:
            db_file = scratch / Path(name).name
            digest = _copy_member(tar, member, db_file)
            if digest != database["sha256"]:
                raise BackupError(f"{archive}: the database file's sha256 {digest} is not the manifest's")
            continue
        sha = name.removeprefix(BLOB_PREFIX)[6:]
        if not (name.startswith(BLOB_PREFIX) and name == _blob_member(sha) and sha in expected_blobs):
            raise BackupError(f"{archive}: unexpected member {name!r} (not in the manifest)")
        target = staging / "blobs" / sha[:2] / sha[2:4] / sha
        target.parent.mkdir(parents=True, exist_ok=True)
        if _copy_member(tar, member, target) != sha or member.size != expected_blobs[sha]:
            raise BackupError(f"{archive}: blob {sha} is corrupt in the archive (its bytes do not hash to its name)")
        seen.add(sha)
        if len(seen) % 500 == 0:
            progress(f"{len(seen)} of {len(expected_blobs)} blobs checked")
    absent = sorted(set(expected_blobs) - seen)
    if absent:
        raise BackupError(f"{archive}: {len(absent)} blobs of the manifest are missing, e.g. {absent[0]}")
    if db_file is None:
        raise BackupError(f"{archive}: the database file {database['member']} is missing")
    lost = set(manifest["referenced_blobs"]) - seen - set(manifest["missing_blobs"])
    if lost:
        raise BackupError(f"{archive}: the database refers to {len(lost)} blobs the archive lacks, e.g. {min(lost)}")
    return db_file


def _copy_member(tar: tarfile.TarFile, member: tarfile.TarInfo, target: Path) -> str:
    source = tar.extractfile(member)
    assert source is not None
    digest = hashlib.sha256()
    with target.open("wb") as out:
        while chunk := source.read(_CHUNK):
            digest.update(chunk)
            out.write(chunk)
        out.flush()
        os.fsync(out.fileno())
    return digest.hexdigest()


def _compare_counts(found: dict[str, int], manifest: dict[str, Any], archive: Path) -> None:
    wanted: dict[str, int] = manifest["database"]["tables"]
    if found != wanted:
        diffs = [f"{t}: {found.get(t)} rows, the backup has {wanted.get(t)}"
                 for t in sorted(set(found) | set(wanted)) if found.get(t) != wanted.get(t)]
        raise BackupError(f"{archive}: the restored database differs from the manifest: {'; '.join(diffs[:5])}")


def _restore_postgres(dump: Path, url: str, manifest: dict[str, Any], force: bool, scratch: Path) -> None:
    """pg_restore's SQL, then a check of every table's count, in one psql transaction."""
    pg_restore, psql = _tool("pg_restore"), _tool("psql")
    conninfo, env = _libpq(url)
    script = scratch / "restore.sql"
    options = ["--no-owner", "--no-privileges"] + (["--clean", "--if-exists"] if force else [])
    result = subprocess.run([pg_restore, *options, f"--file={script}", str(dump)], env=env,
                            capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise BackupError(f"pg_restore could not read the dump: {result.stderr.strip()[-2000:]}")
    schema = '"' + (manifest["database"]["schema"] or "public").replace('"', '""') + '"'
    with script.open("a") as handle:
        for table, count in manifest["database"]["tables"].items():
            quoted = '"' + table.replace('"', '""') + '"'
            handle.write(f"DO $$ BEGIN IF (SELECT COUNT(*) FROM {schema}.{quoted}) <> {int(count)} THEN "
                         f"RAISE EXCEPTION 'table {table}: % rows restored, the backup has {int(count)}', "
                         f"(SELECT COUNT(*) FROM {schema}.{quoted}); END IF; END $$;\n")
    result = subprocess.run([psql, "--no-psqlrc", "--quiet", "--single-transaction", "-v", "ON_ERROR_STOP=1",
                             f"--file={script}", f"--dbname={conninfo}"], env=env, capture_output=True, text=True,
                            check=False)
    if result.returncode != 0:
        raise BackupError(f"restoring into PostgreSQL failed and was rolled back: {result.stderr.strip()[-2000:]}")


def restore_backup(archive: Path, data_dir: Path, database_url: str | None = None, force: bool = False,
                   progress: Progress = _quiet, in_place: bool | None = None) -> dict[str, Any]:
    """Restore ``archive`` into ``data_dir`` (its SQLite database and blobs, or its blobs and the
    PostgreSQL database at ``database_url``); returns the manifest. Refuses a target that holds
    anything unless ``force``; checks every blob and count before the target changes.

    The checked files are renamed into place from a staging folder beside ``data_dir``; where that
    cannot be (``in_place``, by default when ``data_dir`` is a mount point such as a container's
    volume, or its parent is not writable) the staging folder is inside it and its entries move."""
    data_dir = data_dir.resolve()
    if data_dir.exists() and not data_dir.is_dir():
        raise BackupError(f"--data-dir: {data_dir} is not a folder")
    if in_place is None:
        in_place = data_dir.is_dir() and (os.path.ismount(data_dir) or not os.access(data_dir.parent, os.W_OK))
    try:
        return _restore(archive, data_dir, database_url, force, progress, in_place)
    except (tarfile.TarError, EOFError, zlib.error) as exc:
        raise BackupError(f"{archive}: the archive is damaged: {exc}") from exc


def _restore(archive: Path, data_dir: Path, database_url: str | None, force: bool,
             progress: Progress, in_place: bool) -> dict[str, Any]:
    with tarfile.open(archive, "r:*") as tar:
        manifest = read_manifest(tar, archive)
        kind = manifest["database"]["kind"]
        if kind == "postgresql" and not (database_url or "").startswith("postgresql"):
            raise BackupError("this backup holds a PostgreSQL database: give --database-url postgresql+psycopg://… "
                              "of the (empty) database to restore into")
        if kind == "sqlite" and database_url:
            raise BackupError("this backup holds a SQLite database, restored into the data dir: --database-url "
                              "is for PostgreSQL backups")
        if not force and not _is_empty_dir(data_dir):
            raise BackupError(f"--data-dir: {data_dir} is not empty; give --force to replace what it holds")
        if kind == "postgresql" and not force and (existing := _postgres_tables(str(database_url))):
            raise BackupError(f"--database-url: the database already has tables ({', '.join(existing[:5])}); "
                              "give --force to replace them, or restore into a new database")
        work = data_dir if in_place else data_dir.parent
        work.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{data_dir.name}.restoring-", dir=work))
        try:
            with tempfile.TemporaryDirectory(prefix=".crowdgrasp-restore-", dir=work) as scratch_name:
                scratch = Path(scratch_name)
                progress(f"unpacking and checking {manifest['blobs']['count']} blobs and the database")
                db_file = _unpack(tar, manifest, staging, scratch, archive, progress)
                if kind == "sqlite":
                    _check_sqlite(db_file, manifest, archive)
                    os.replace(db_file, staging / SQLITE_FILE)
                else:
                    progress("restoring the PostgreSQL database (one transaction)")
                    _restore_postgres(db_file, str(database_url), manifest, force, scratch)
            if in_place:
                _swap_entries(staging, data_dir)
            else:
                _swap_into_place(staging, data_dir)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    log.info("restored %s into %s: %d rows in %d tables, %d blobs", archive, data_dir,
             sum(manifest["database"]["tables"].values()), len(manifest["database"]["tables"]),
             manifest["blobs"]["count"])
    return manifest


def _check_sqlite(db_file: Path, manifest: dict[str, Any], archive: Path) -> None:
    conn = sqlite3.connect(f"file:{db_file}?mode=ro", uri=True)
    try:
        verdict = conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()
    if verdict != "ok":
        raise BackupError(f"{archive}: the SQLite database fails its integrity check: {verdict}")
    tables, _revision_found, referenced = _sqlite_facts(db_file)
    _compare_counts(tables, manifest, archive)
    if referenced != set(manifest["referenced_blobs"]):
        raise BackupError(f"{archive}: the database refers to other blobs than the manifest lists")


def _swap_into_place(staging: Path, data_dir: Path) -> None:
    """Rename the checked folder into place; what the target held (only with --force) goes after."""
    if not data_dir.exists():
        os.rename(staging, data_dir)
        return
    aside = data_dir.with_name(f".{data_dir.name}.replaced-{datetime.now(UTC):%Y%m%dT%H%M%S%f}")
    os.rename(data_dir, aside)
    try:
        os.rename(staging, data_dir)
    except BaseException:
        os.rename(aside, data_dir)
        raise
    shutil.rmtree(aside, ignore_errors=True)


def _swap_entries(staging: Path, data_dir: Path) -> None:
    """The same swap inside ``data_dir`` (a mount point cannot be renamed): its old entries move
    aside, the staged ones in; if a move fails, everything moves back."""
    aside = Path(tempfile.mkdtemp(prefix=".replaced-", dir=data_dir))
    old = [entry for entry in data_dir.iterdir() if entry not in (staging, aside)]
    for entry in old:
        os.rename(entry, aside / entry.name)
    moved: list[str] = []
    try:
        for entry in list(staging.iterdir()):
            os.rename(entry, data_dir / entry.name)
            moved.append(entry.name)
    except BaseException:
        for name in moved:
            os.rename(data_dir / name, staging / name)
        for entry in list(aside.iterdir()):
            os.rename(entry, data_dir / entry.name)
        aside.rmdir()
        raise
    staging.rmdir()
    shutil.rmtree(aside, ignore_errors=True)
