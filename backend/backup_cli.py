"""``crowdgrasp backup create`` / ``restore`` / ``verify``: one archive of the database and the blob store."""

from __future__ import annotations

import tarfile
from pathlib import Path

import click

from backend.backup import BackupError, create_backup, read_manifest, restore_backup
from backend.core.config import Settings


def _say(message: str) -> None:
    click.echo(message, err=True)


@click.group()
def backup() -> None:
    """Back up the database and the blob store into one archive, and restore it (see docs/deploy.md)."""


@backup.command("create")
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="The archive to write; a folder: crowdgrasp-backup-<UTC time>.tar.gz inside it.")
@click.option("--data-dir", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Overrides CROWDGRASP_DATA_DIR (the database URL and blob dir come from the settings).")
def create(out: Path, data_dir: Path | None) -> None:
    """Back up the configured database (SQLite's online backup, or pg_dump) and every blob, while the
    platform runs."""
    settings = Settings(data_dir=data_dir) if data_dir is not None else Settings()
    try:
        path, manifest = create_backup(settings, out, progress=_say)
    except BackupError as exc:
        raise click.ClickException(str(exc)) from exc
    tables = manifest["database"]["tables"]
    click.echo(f"wrote {path}: {manifest['database']['kind']} database, {sum(tables.values())} rows in "
               f"{len(tables)} tables, {manifest['blobs']['count']} blobs ({manifest['blobs']['bytes']} bytes)")
    if manifest["missing_blobs"]:
        click.echo(f"warning: the database refers to {len(manifest['missing_blobs'])} blobs missing from the "
                   f"store, e.g. {manifest['missing_blobs'][0]}", err=True)


@backup.command("restore")
@click.argument("archive", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--data-dir", required=True, type=click.Path(path_type=Path),
              help="Where the restored install lives: its blobs (and SQLite database). Must be empty or absent.")
@click.option("--database-url", default=None,
              help="PostgreSQL backups: the empty database to restore into (SQLAlchemy URL).")
@click.option("--force", is_flag=True, help="Replace what the data dir (and the database) already hold.")
def restore(archive: Path, data_dir: Path, database_url: str | None, force: bool) -> None:
    """Restore an archive: every blob and table count is checked before the target changes, and a
    failed restore leaves the target as it was."""
    try:
        manifest = restore_backup(archive, data_dir, database_url, force, progress=_say)
    except BackupError as exc:
        raise click.ClickException(str(exc)) from exc
    tables = manifest["database"]["tables"]
    click.echo(f"restored {archive} into {data_dir}: {sum(tables.values())} rows in {len(tables)} tables, "
               f"{manifest['blobs']['count']} blobs; start the platform with CROWDGRASP_DATA_DIR={data_dir}"
               + (" and CROWDGRASP_DATABASE_URL set to that database" if database_url else "")
               + ", after `crowdgrasp db upgrade` if this release is newer than the backup")


@backup.command("show")
@click.argument("archive", type=click.Path(exists=True, dir_okay=False, path_type=Path))
def show(archive: Path) -> None:
    """Print an archive's manifest summary: when, which database, rows per table, blobs."""
    try:
        with tarfile.open(archive, "r:*") as tar:
            manifest = read_manifest(tar, archive)
    except (BackupError, tarfile.TarError) as exc:
        raise click.ClickException(str(exc)) from exc
    database = manifest["database"]
    click.echo(f"{archive}: made {manifest['created_at']} by crowdgrasp {manifest['crowdgrasp_version']}")
    click.echo(f"database: {database['kind']} at migration {database['revision']}")
    for table, count in sorted(database["tables"].items()):
        click.echo(f"  {table:<24} {count:>8}")
    click.echo(f"blobs: {manifest['blobs']['count']} ({manifest['blobs']['bytes']} bytes), "
               f"{len(manifest['missing_blobs'])} referenced but missing")
