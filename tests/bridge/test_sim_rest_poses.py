"""The sim's rest poses: every way it lays an object is one the object stays in.

pybullet poses a body by its inertial frame, not by the mesh's axes; the rest poses are chosen in
that frame, an object too tall on a face is never stood on it, and a drop in the physics confirms
each (a bottle stood on its narrow edge tips over).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from robot_bridge.config import default_objects_dir
from robot_bridge.sim import objects
from robot_bridge.sim.objects import SETTLE_TILT_DEGREES, candidate_orientations, prepare_object, settled_tilt

pytestmark = pytest.mark.timeout(120)

#: Long, flat, boxy and round scans: the grasp benchmark's six, the long tools, a clamp, two bottles.
OBJECTS = ["correction_fluid", "glue_1", "large_marker", "soap", "plastic_apple", "plastic_plum", "knife",
           "repellent", "small_clamp", "shampoo"]


def test_a_bar_may_lie_flat_or_on_its_side_a_plate_only_flat_and_a_ball_every_way() -> None:
    assert candidate_orientations(np.array([0.145, 0.018, 0.017])) == [(0.0, 0.0, 0.0), (np.pi / 2, 0.0, 0.0)]
    assert candidate_orientations(np.array([0.10, 0.08, 0.01])) == [(0.0, 0.0, 0.0)]
    assert len(candidate_orientations(np.array([0.078, 0.076, 0.077]))) == 3
    # the thinnest side down is always among them, whichever axis it is
    assert candidate_orientations(np.array([0.10, 0.01, 0.08])) == [(np.pi / 2, 0.0, 0.0)]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory: pytest.TempPathFactory) -> dict[str, objects.ObjectModel]:
    root = default_objects_dir()
    if not (root / OBJECTS[0] / "collision.obj").exists():
        pytest.skip("scanned objects not available")
    cache = tmp_path_factory.mktemp("urdf")
    return {name: prepare_object(root / name, cache) for name in OBJECTS}


@pytest.mark.parametrize("name", OBJECTS)
def test_every_rest_pose_the_sim_lays_an_object_in_is_one_it_stays_in(
        name: str, prepared: dict[str, objects.ObjectModel]) -> None:
    model = prepared[name]
    # the frame the rest poses are chosen in is the one pybullet poses the body by
    client = p.connect(p.DIRECT)
    try:
        inertial = p.getDynamicsInfo(p.loadURDF(str(model.urdf_path), physicsClientId=client), -1,
                                     physicsClientId=client)[4]
    finally:
        p.disconnect(client)
    assert np.allclose(Rotation.from_quat(inertial).as_matrix(), model.mass.principal_axes, atol=1e-4)
    assert model.rest_orientations
    candidates = candidate_orientations(model.mass.principal_extent)
    stays = {euler: settled_tilt(model.urdf_path, euler) < SETTLE_TILT_DEGREES for euler in candidates}
    if any(stays.values()):
        assert model.rest_orientations == tuple(e for e in candidates if stays[e]), (name, stays)
    else:  # it rolls whichever way it is laid
        assert model.rest_orientations == tuple(candidates), name
    extent = model.mass.principal_extent
    if extent[0] > 2.5 * extent[2]:  # long or flat: never stood on its end
        assert (0.0, np.pi / 2, 0.0) not in model.rest_orientations, name


def test_the_objects_a_study_puts_out_each_lie_at_least_one_way(prepared: dict[str, objects.ObjectModel]) -> None:
    # the thin bottle tips off its narrow edge; lying flat stays, so it has one rest pose, not three
    assert prepared["correction_fluid"].rest_orientations == ((0.0, 0.0, 0.0),)
    assert len(prepared["plastic_apple"].rest_orientations) == 3
    assert len(prepared["plastic_plum"].rest_orientations) == 3  # it rolls off each: any way is a rest pose


def test_rest_poses_are_cached_by_the_urdf_and_the_rule(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    source = default_objects_dir() / "soap"
    if not (source / "collision.obj").exists():
        pytest.skip("scanned objects not available")
    first = prepare_object(source, tmp_path / "a")
    cached = list((tmp_path / "cache" / "crowdgrasp" / "meshes" / "rest-poses").glob("soap-*.json"))
    assert len(cached) == 1
    calls: list[object] = []

    def counted(*args: object) -> float:
        calls.append(args)
        return 0.0
    monkeypatch.setattr(objects, "settled_tilt", counted)
    assert prepare_object(source, tmp_path / "a").rest_orientations == first.rest_orientations and not calls
    cached[0].write_text("not json")  # a damaged cache entry is recomputed, not trusted
    assert prepare_object(source, tmp_path / "a").rest_orientations and calls
