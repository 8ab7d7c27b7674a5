"""crowdgrasp backup: an archive made while the platform runs (and takes writes) restores into a fresh
data dir (and, on PostgreSQL, a fresh database), where the API finds every record and blob.

Runs on SQLite and PostgreSQL through the ``api`` fixture; the commands run as real processes.
"""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
import tarfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import psycopg
import pytest
from click.testing import CliRunner
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select
from sqlalchemy.engine import make_url

from backend.backup import BackupError, create_backup, restore_backup
from backend.core.blobstore import BlobStore
from backend.core.db import Base, engine_for, make_engine
from backend.core.migrate import upgrade
from backend.main import create_app
from backend.models import ObjectModelRow
from crowdgrasp.cli import main
from tests.backend.conftest import Api, live_slot, make_settings, make_world, register
from tests.backend.test_grasps import metadata, small_cloud, upload
from tests.conftest import POSTGRES_URL, REALDATA
from worker.perception.io import pcd_bytes

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def crowdgrasp(*args: str, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "crowdgrasp.cli", *args], cwd=ROOT, env={**os.environ, **env},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finished(process: subprocess.Popen[str], timeout: float = 120) -> tuple[int, str]:
    out, err = process.communicate(timeout=timeout)
    return process.returncode, out + err


@contextmanager
def empty_postgres_database() -> Iterator[str]:
    base = make_url(POSTGRES_URL)
    name = f"crowdgrasp_restore_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    admin = psycopg.connect(base.set(drivername="postgresql").render_as_string(hide_password=False),
                            autocommit=True, connect_timeout=5)
    admin.execute(f'CREATE DATABASE "{name}"')
    url = base.set(database=name).render_as_string(hide_password=False)
    try:
        yield url
    finally:
        engine_for(url).dispose()
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


def rows_by_key(engine: Engine) -> dict[str, dict[tuple, tuple]]:
    """Every row of every table, keyed by primary key."""
    found: dict[str, dict[tuple, tuple]] = {}
    with engine.connect() as conn:
        for table in Base.metadata.sorted_tables:
            keys = [c.name for c in table.primary_key.columns]
            found[table.name] = {tuple(row._mapping[k] for k in keys): tuple(row)
                                 for row in conn.execute(select(table))}
    return found


def seed_study(api: Api) -> dict:
    """A study with two participants' sessions, three grasps with their clouds and a model."""
    w = make_world(api)
    clouds = [(REALDATA / "milk_color.pcd").read_bytes(), pcd_bytes(small_cloud(seed=1)), pcd_bytes(small_cloud(seed=2))]
    sessions, grasps = [], []
    for n, email in enumerate(["p1@example.org", "p2@example.org"]):
        participant = register(api, email)
        begun = api.post(f"/appointments/{live_slot(api, w, participant)}/begin", participant).json()
        sessions.append(begun["session_id"])
        for data in clouds[n::2]:
            answer = upload(api, w.robot["token"], data, metadata(raw_label="milk" if n == 0 else "mug"))
            assert answer.status_code == 201, answer.text
            grasps.append((answer.json()["id"], data))
        if n == 0:  # one robot, one session at a time: the first ends, the second stays live
            ended = api.post(f"/sessions/{sessions[0]}/end", participant)
            assert ended.status_code == 200, ended.text
    buffer = io.BytesIO()
    rng = np.random.default_rng(0)
    np.savez_compressed(buffer, points=rng.normal(0, 0.05, (300, 3)).astype(np.float32),
                        colors=rng.random((300, 3)).astype(np.float32))
    with api.session() as db:
        model = ObjectModelRow(study_id=w.study["id"], label="milk", blob_sha256=BlobStore(api.settings.blob_root).put(
            buffer.getvalue()), points=300, views=[grasps[0][0]], grasps=[], active=True)
        db.add(model)
        db.commit()
        model_id = model.id
    return {"world": w, "sessions": sessions, "grasps": grasps, "model": model_id}


def test_backup_while_running_restores_every_record_and_blob(api: Api, database_url: str, tmp_path: Path) -> None:
    seeded = seed_study(api)
    w = seeded["world"]
    source = engine_for(database_url)
    before = rows_by_key(source)
    env = {"CROWDGRASP_DATA_DIR": str(api.settings.data_dir), "CROWDGRASP_DATABASE_URL": database_url}
    backups = tmp_path / "backups"
    backups.mkdir()

    # participants keep signing up while the backup runs: it must still be one consistent snapshot
    running = crowdgrasp("backup", "create", "--out", str(backups), env=env)
    signups = 0
    while running.poll() is None:
        register(api, f"late-{signups}@example.org")
        signups += 1
    code, output = finished(running)
    assert code == 0, output
    assert signups > 0, "no write happened while the backup ran"
    [archive] = backups.glob("crowdgrasp-backup-*.tar.gz")
    assert archive.stat().st_mode & 0o077 == 0, "the archive holds secrets: only its owner may read it"
    with tarfile.open(archive) as tar:
        manifest = json.load(tar.extractfile("manifest.json"))  # type: ignore[arg-type]
    assert manifest["database"]["kind"] == ("sqlite" if api.settings.is_sqlite else "postgresql")
    assert manifest["missing_blobs"] == [] and len(manifest["referenced_blobs"]) == 4

    restored_dir = tmp_path / "restored"
    with (empty_postgres_database() if not api.settings.is_sqlite else _no_database()) as target_url:
        extra = ["--database-url", target_url] if target_url else []
        code, output = finished(crowdgrasp("backup", "restore", str(archive), "--data-dir", str(restored_dir),
                                           *extra, env={}))
        assert code == 0, output
        restored_url = target_url or f"sqlite:///{restored_dir / 'crowdgrasp.db'}"
        restored_engine = make_engine(restored_url)
        try:
            restored = rows_by_key(restored_engine)
        finally:
            restored_engine.dispose()

        # row by row: everything from before the backup, every row equal to the source's, the counts the manifest's
        after = rows_by_key(source)
        for table, rows in restored.items():
            assert set(before[table]) <= set(rows), f"{table}: rows from before the backup are missing"
            for key, row in rows.items():
                assert after[table].get(key) == row, f"{table} {key}: restored {row}, source {after[table].get(key)}"
            assert len(rows) == manifest["database"]["tables"][table], table
        assert len(restored["users"]) >= len(before["users"]), "late sign-ups are either wholly in or out"
        # every blob, byte for byte
        source_blobs, restored_blobs = BlobStore(api.settings.blob_root), BlobStore(restored_dir / "blobs")
        for sha in manifest["blobs"]["files"]:
            assert restored_blobs.get(sha) == source_blobs.get(sha)

        # the API on the restored install finds every record and serves every cloud
        restored_settings = make_settings(restored_url, restored_dir)
        with TestClient(create_app(restored_settings, run_reaper=False)) as client:
            def get(path: str) -> object:
                response = client.get(f"/api/v1{path}", headers={"Authorization": f"Bearer {w.researcher}"})
                assert response.status_code == 200, f"{path}: {response.status_code} {response.text[:300]}"
                return response.json() if "json" in response.headers["content-type"] else response.content

            assert get(f"/studies/{w.study['id']}") == api.get(f"/studies/{w.study['id']}", w.researcher).json()
            for session_id in seeded["sessions"]:
                mine, theirs = get(f"/sessions/{session_id}"), api.get(f"/sessions/{session_id}", w.researcher).json()
                assert isinstance(mine, dict)
                mine.pop("seconds_left"), theirs.pop("seconds_left")  # the clock moved on between the two reads
                assert mine == theirs
            for grasp_id, data in seeded["grasps"]:
                assert get(f"/grasps/{grasp_id}") == api.get(f"/grasps/{grasp_id}", w.researcher).json()
                assert get(f"/grasps/{grasp_id}/cloud.pcd") == data
            model = seeded["model"]
            assert get(f"/models/{model}/cloud.ply") == api.get(f"/models/{model}/cloud.ply", w.researcher).content
            assert get("/health?deep=true&robots=false")["database"]["ok"]  # type: ignore[index]

        # a second restore onto the restored install is refused without --force, and changes nothing
        with pytest.raises(BackupError, match="is not empty; give --force"):
            restore_backup(archive, restored_dir, target_url)
        if target_url:  # an empty folder, but a database that has tables
            with pytest.raises(BackupError, match="already has tables"):
                restore_backup(archive, tmp_path / "other", target_url)
        restore_backup(archive, restored_dir, target_url, force=True)
        again = make_engine(restored_url)
        try:
            counts = {table: len(rows) for table, rows in rows_by_key(again).items()}
        finally:
            again.dispose()
        assert counts == {table: manifest["database"]["tables"][table] for table in counts}
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [], "no staging folder is left"


@contextmanager
def _no_database() -> Iterator[None]:
    yield None


def test_a_damaged_archive_is_refused_and_the_target_untouched(tmp_path: Path) -> None:
    settings = make_settings(f"sqlite:///{tmp_path / 'src' / 'crowdgrasp.db'}", tmp_path / "src")
    settings.data_dir.mkdir()
    upgrade(settings.sqlalchemy_url)
    blobs = BlobStore(settings.blob_root)
    kept = [blobs.put(f"cloud {n}".encode()) for n in range(3)]
    archive, manifest = create_backup(settings, tmp_path / "good.tar.gz")
    assert sorted(manifest["blobs"]["files"]) == sorted(kept)
    shown = CliRunner().invoke(main, ["backup", "show", str(archive)])
    assert shown.exit_code == 0 and "database: sqlite at migration" in shown.output, shown.output
    assert f"blobs: 3 ({manifest['blobs']['bytes']} bytes)" in shown.output
    assert re.search(r"users\s+0\n", shown.output), shown.output

    # the same archive with one blob's bytes changed under its name
    damaged = tmp_path / "damaged.tar.gz"
    with tarfile.open(archive) as src, tarfile.open(damaged, "w:gz") as dst:
        for member in src:
            data = src.extractfile(member).read()  # type: ignore[union-attr]
            if member.name.endswith(kept[1]):
                data = b"cloud X"
            dst.addfile(member, io.BytesIO(data))
    target = tmp_path / "target"
    with pytest.raises(BackupError, match=f"blob {kept[1]} is corrupt"):
        restore_backup(damaged, target)
    assert not target.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]

    # a truncated archive, and a file that is no backup at all
    truncated = tmp_path / "truncated.tar.gz"
    truncated.write_bytes(archive.read_bytes()[: archive.stat().st_size // 2])
    with pytest.raises(BackupError, match="damaged|missing"):
        restore_backup(truncated, target)
    assert not target.exists()
    with pytest.raises(BackupError, match="--database-url is for PostgreSQL"):
        restore_backup(archive, target, database_url=POSTGRES_URL)
    restore_backup(archive, target)
    assert sorted(p.name for p in (target / "blobs").rglob("*") if p.is_file()) == sorted(kept)

    # in place, as into a container's volume (a mount point cannot be renamed): entries swap inside it
    (target / "stale.txt").write_text("from before")
    with pytest.raises(BackupError, match="not empty"):
        restore_backup(archive, target, in_place=True)
    restore_backup(archive, target, force=True, in_place=True)
    assert sorted(p.name for p in target.iterdir()) == ["blobs", "crowdgrasp.db"]
    assert sorted(p.name for p in (target / "blobs").rglob("*") if p.is_file()) == sorted(kept)


def test_a_postgresql_backup_without_pg_dump_says_what_to_install(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "no-tools"))
    with pytest.raises(BackupError, match="need pg_dump .*postgresql-client"):
        create_backup(make_settings(POSTGRES_URL, tmp_path), tmp_path / "backup.tar.gz")
    assert not (tmp_path / "backup.tar.gz").exists()
