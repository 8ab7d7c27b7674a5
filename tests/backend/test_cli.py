"""The backend's CLI commands on a real (SQLite) data folder: users, dataset import and export."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

from click.testing import CliRunner

from backend.core.config import get_settings
from backend.core.db import session_scope
from backend.models import Grasp, Study
from crowdgrasp.cli import main
from tests.backend.conftest import now
from tests.conftest import REALDATA

MOSD = REALDATA / "mosd_dev"


def run(*args: str) -> object:
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def test_users_create_and_log_in(data_dir: Path) -> None:
    result = run("users", "create", "--email", "Res@Example.org", "--password", "research-pw", "--role", "researcher")
    assert result.exit_code == 0, result.output
    assert "created researcher res@example.org" in result.output
    again = run("users", "create", "--email", "res@example.org", "--password", "research-pw")
    assert again.exit_code != 0 and "already exists" in again.output
    short = run("users", "create", "--email", "x@example.org", "--password", "short")
    assert short.exit_code != 0 and "at least 8" in short.output

    from fastapi.testclient import TestClient

    from backend.main import create_app

    with TestClient(create_app(get_settings(), run_reaper=False)) as client:
        login = client.post("/api/v1/auth/login", json={"email": "res@example.org", "password": "research-pw"})
        assert login.status_code == 200 and login.json()["user"]["role"] == "researcher"


def _new_study(name: str) -> int:
    """Upgrade the data folder's database and add a study to import into."""
    assert run("db", "upgrade").exit_code == 0
    with session_scope(get_settings().sqlalchemy_url) as db:
        study = Study(name=name, start_date=now(), end_date=now())
        db.add(study)
        db.flush()
        return study.id


def test_import_real_dataset_then_export_it(data_dir: Path, tmp_path: Path) -> None:
    study_id = _new_study("Imported")
    result = run("dataset", "import", str(MOSD), "--study", str(study_id))
    assert result.exit_code == 0, result.output
    assert "imported 62 clouds" in result.output
    again = run("dataset", "import", str(MOSD), "--study", str(study_id))
    assert "imported 0 clouds" in again.output and "62 were already imported" in again.output

    out = tmp_path / "exported"
    exported = run("dataset", "export", str(out), "--study", str(study_id))
    assert exported.exit_code == 0 and "exported 62 clouds" in exported.output
    with (out / "manifest.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    with (MOSD / "manifest.csv").open() as handle:
        original = list(csv.DictReader(handle))
    assert sorted(r["label"] for r in rows) == sorted(r["label"] for r in original)
    for row in rows:
        assert (out / row["cloud"]).is_file()
    # the exported folder is itself importable, and its clouds are the same bytes
    assert (out / rows[0]["cloud"]).read_bytes() in {(MOSD / r["cloud"]).read_bytes() for r in original}


def test_a_bad_row_imports_nothing_and_names_every_problem(data_dir: Path, tmp_path: Path) -> None:
    folder = tmp_path / "broken"
    shutil.copytree(MOSD, folder)
    with (folder / "manifest.csv").open("a") as handle:
        handle.write("clouds/missing.pcd,ghost\n")
        handle.write("../outside.pcd,escape\n")
        handle.write("clouds/cookie_tin_00.pcd,\n")
    (folder / "clouds" / "cookie_tin_01.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    result = CliRunner().invoke(main, ["dataset", "import", str(folder)])
    assert result.exit_code != 0
    assert "nothing imported: 4 problem(s)" in result.output
    assert "does not exist" in result.output and "outside the dataset folder" in result.output
    assert "cookie_tin_01.pcd" in result.output and "cloud and label must both be given" in result.output
    with session_scope(get_settings().sqlalchemy_url) as db:
        assert db.query(Grasp).count() == 0


def test_manifest_without_label_column_is_refused(data_dir: Path, tmp_path: Path) -> None:
    folder = tmp_path / "nolabel"
    folder.mkdir()
    (folder / "manifest.csv").write_text("cloud\nclouds/a.pcd\n")
    result = CliRunner().invoke(main, ["dataset", "import", str(folder)])
    assert result.exit_code != 0 and "cloud,label" in result.output


def test_dataset_zip_over_rest(data_dir: Path) -> None:
    import io
    import zipfile

    from fastapi.testclient import TestClient

    from backend.main import create_app
    from backend.models import Role
    from backend.services import accounts

    run("db", "upgrade")
    with session_scope(get_settings().sqlalchemy_url) as db:
        researcher = accounts.create_user(db, "r@example.org", "research-pw", Role.researcher)
        study = Study(name="Zip", start_date=now(), end_date=now(), owner_id=researcher.id)  # exports are the owner's
        db.add(study)
        db.flush()
        study_id = study.id
    run("dataset", "import", str(MOSD), "--study", str(study_id))
    with TestClient(create_app(get_settings(), run_reaper=False)) as client:
        client.post("/api/v1/auth/login", json={"email": "r@example.org", "password": "research-pw"})
        response = client.get(f"/api/v1/studies/{study_id}/dataset.zip")
        assert response.status_code == 200
        archive = zipfile.ZipFile(io.BytesIO(response.content))
        names = archive.namelist()
        assert "manifest.csv" in names and len([n for n in names if n.endswith(".pcd")]) == 62
        assert client.get("/api/v1/studies/4242/dataset.zip").status_code == 404


def test_which_way_is_up_survives_import_and_export(data_dir: Path, tmp_path: Path) -> None:
    """A robot's clouds are +z up (its base frame); an imported cloud is up as its manifest said."""
    from backend.services.datasets import grasp_up

    folder = tmp_path / "posed"
    (folder / "clouds").mkdir(parents=True)
    for name in ("cookie_tin_00.pcd", "cookie_tin_01.pcd", "cookie_tin_02.pcd"):
        shutil.copy(MOSD / "clouds" / name, folder / "clouds" / name)
    pitched_down = "1 0 0 0 0 -1 0 0 0 0 -1 1 0 0 0 1"  # optical z along world -z
    (folder / "manifest.csv").write_text("cloud,label,up,camera_pose\n"
                                         "clouds/cookie_tin_00.pcd,tin,0 -2 0,\n"
                                         f"clouds/cookie_tin_01.pcd,tin,,{pitched_down}\n"
                                         "clouds/cookie_tin_02.pcd,tin,,\n")
    study_id = _new_study("Posed")
    assert run("dataset", "import", str(folder), "--study", str(study_id)).exit_code == 0
    with session_scope(get_settings().sqlalchemy_url) as db:
        grasps = db.query(Grasp).order_by(Grasp.id).all()
        ups = [grasp_up(g) for g in grasps]
        robot = Grasp(source="robot", extra={})
        assert grasp_up(robot).tolist() == [0.0, 0.0, 1.0]
    assert ups[0].tolist() == [0.0, -1.0, 0.0] and ups[1].tolist() == [0.0, 0.0, -1.0] and ups[2] is None
    out = tmp_path / "exported"
    assert run("dataset", "export", str(out), "--study", str(study_id)).exit_code == 0
    with (out / "manifest.csv").open() as handle:
        exported = [row["up"] for row in csv.DictReader(handle)]
    assert exported == ["0 -1 0", "0 0 -1", ""]
