"""``crowdgrasp models build --dataset`` then ``crowdgrasp recognize`` on real Kinect views."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from crowdgrasp.cli import main
from tests.conftest import REALDATA

pytestmark = pytest.mark.slow
MOSD = REALDATA / "mosd_dev"


def test_build_from_a_dataset_folder_and_recognise(data_dir: Path, tmp_path: Path) -> None:
    rows = [r for r in csv.DictReader((MOSD / "manifest.csv").open()) if r["label"] in ("cookie_tin", "white_bowl")]
    train, held_out = [r for r in rows if r["cloud"][-6:-4] in ("00", "01", "02")], [r for r in rows if r["cloud"].endswith("07.pcd")]
    folder = tmp_path / "train"
    (folder / "clouds").mkdir(parents=True)
    for r in train:
        shutil.copy(MOSD / r["cloud"], folder / r["cloud"])
    (folder / "clouds" / "broken.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 5\nDATA binary\n")
    with (folder / "manifest.csv").open("w") as handle:
        handle.write("cloud,label\n" + "".join(f"{r['cloud']},{r['label']}\n" for r in train) + "clouds/broken.pcd,ghost\n")

    built = CliRunner().invoke(main, ["models", "build", "--dataset", str(folder)], catch_exceptions=False)
    assert built.exit_code == 0, built.output
    assert "of 2 objects from 6 views" in built.output
    assert "broken.pcd" in built.output  # skipped, and said so
    listed = CliRunner().invoke(main, ["models", "list"]).output
    assert "cookie_tin" in listed and "white_bowl" in listed

    for r in held_out:
        answer = CliRunner().invoke(main, ["recognize", str(MOSD / r["cloud"]), "--json"], catch_exceptions=False)
        assert answer.exit_code == 0, answer.output
        assert json.loads(answer.output[answer.output.index("{"):])["label"] == r["label"]

    bad = CliRunner().invoke(main, ["recognize", str(folder / "clouds" / "broken.pcd")])
    assert bad.exit_code != 0 and "truncated" in bad.output
