"""Dataset folders: the optional pose columns that tell the builder which way is up."""

from __future__ import annotations

import numpy as np
import pytest

from worker.datasets import load_dataset, read_manifest
from worker.perception.cloud import Cloud
from worker.perception.errors import CloudError
from worker.perception.io import write_pcd


def _folder(tmp_path, rows: list[str], header: str) -> None:
    cloud = Cloud(np.random.default_rng(0).random((50, 3)), np.full((50, 3), 0.5))
    for name in ("a.pcd", "b.pcd", "c.pcd"):
        write_pcd(tmp_path / name, cloud)
    (tmp_path / "manifest.csv").write_text(header + "\n" + "\n".join(rows) + "\n")


def test_up_comes_from_the_up_column_or_the_camera_pose(tmp_path):
    # a camera pitched 90° down: its optical z looks along world -z, so world up is the camera's -z
    pose = "1 0 0 0  0 -1 0 0  0 0 -1 1  0 0 0 1"
    _folder(tmp_path, ["a.pcd,mug,0 0 2,", f"b.pcd,mug,,{pose}", "c.pcd,mug,,"], "cloud,label,up,camera_pose")
    a, b, c = read_manifest(tmp_path)
    np.testing.assert_allclose(a.up, [0, 0, 1])
    np.testing.assert_allclose(b.up, [0, 0, -1])
    assert c.up is None and b.camera_pose.shape == (4, 4)


@pytest.mark.parametrize("row, column", [("a.pcd,mug,0 0,", "up"), ("a.pcd,mug,0 0 0,", "up"),
                                         ("a.pcd,mug,,1 2 3", "camera_pose"), ("a.pcd,mug,x y z,", "up")])
def test_a_malformed_pose_column_names_the_file_and_column(tmp_path, row, column):
    _folder(tmp_path, [row, "b.pcd,mug,,"], "cloud,label,up,camera_pose")
    entry = read_manifest(tmp_path)[0]
    with pytest.raises(CloudError, match=f"a.pcd: the {column} column"):
        _ = entry.up
    good, bad = load_dataset(tmp_path)
    assert [e.path.name for e, _ in good] == ["b.pcd"]
    assert len(bad) == 1 and bad[0][0].endswith("a.pcd") and column in bad[0][1]
