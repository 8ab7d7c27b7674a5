"""Unit tests of the bridge's pure parts: MAC, mass properties, segmentation, TF, messages."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot_bridge.auth import AuthError, compute_mac, verify_auth
from robot_bridge.messages import point_cloud2, read_point_cloud2, read_pose_stamped
from robot_bridge.perception import gripper_filter_boxes, kinect_depth_noise, segment_nearest_object, self_filter
from robot_bridge.sim.objects import decimate_obj, mass_properties, read_convex_parts
from robot_bridge.sim.scene import section_at, table_sections
from robot_bridge.tf import TfBuffer
from tests.conftest import SHARED

pytestmark = pytest.mark.timeout(60)


def test_mac_matches_the_rosauth_worked_example() -> None:
    mac = compute_mac("abcdefghijklmnop", "192.168.1.101", "192.168.1.111", "xyzabc", 1700000000, "admin", 1700000120)
    assert mac == ("982c7fa52085714b781f045ab6e94c99190d6caa801a9f2c7c49a7aa84cf1ee7"
                   "9aab77f904ffd8c1b2158903f0699426a73c3c70341bf3a22709844d757ff9cc")


def test_mac_is_checked_over_all_128_characters() -> None:
    now = int(time.time())
    fields = {"client": "1.2.3.4", "dest": "robot:7", "rand": "r", "t": now, "level": "control", "end": now + 60}
    mac = compute_mac("s" * 16, **fields)  # type: ignore[arg-type]
    assert verify_auth({**fields, "mac": mac}, "s" * 16, "7", now).can_control
    tampered = mac[:100] + ("0" if mac[100] != "0" else "1") + mac[101:]  # beyond rosauth develop's 64
    with pytest.raises(AuthError):
        verify_auth({**fields, "mac": tampered}, "s" * 16, "7", now)
    with pytest.raises(AuthError):
        verify_auth({**fields, "mac": mac[:64]}, "s" * 16, "7", now)
    with pytest.raises(AuthError, match="epoch seconds"):
        verify_auth({**fields, "t": "soon", "mac": mac}, "s" * 16, "7", now)


def _cube_obj(path: Path, size: float) -> None:
    h = size / 2
    corners = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    path.write_text("o convex_0\n" + "".join(f"v {x + 0.1} {y} {z}\n" for x, y, z in corners))


def test_mass_properties_of_a_cube(tmp_path: Path) -> None:
    _cube_obj(tmp_path / "cube.obj", 0.1)
    properties = mass_properties(read_convex_parts(tmp_path / "cube.obj"), density=500.0)
    assert properties.volume == pytest.approx(1e-3, rel=1e-6)
    assert properties.mass == pytest.approx(0.5)
    assert np.allclose(properties.centre_of_mass, [0.1, 0, 0], atol=1e-9)
    assert np.allclose(properties.inertia, np.eye(3) * 0.5 * (0.01 + 0.01) / 12, atol=1e-9)


def test_decimation_keeps_texture_coordinates(tmp_path: Path) -> None:
    source = SHARED / "objects" / "plastic_apple" / "textured.obj"
    if not source.exists():
        pytest.skip("scanned objects not available")
    faces = decimate_obj(source, tmp_path / "apple.obj", 12)
    text = (tmp_path / "apple.obj").read_text()
    assert 100 < faces < 5000 and "vt " in text and "/" in text.split("\nf ", 1)[1].split("\n")[0]


def _tabletop_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A table plane at z 0.5 with a 6 cm cube on it and a second object 30 cm away."""
    table = np.column_stack([rng.uniform(0.3, 0.9, 20000), rng.uniform(-0.5, 0.5, 20000), np.full(20000, 0.5)])
    cube = rng.uniform(-0.03, 0.03, (3000, 3)) + [0.6, 0.1, 0.53]
    other = rng.uniform(-0.02, 0.02, (2000, 3)) + [0.6, -0.2, 0.52]
    floor = np.column_stack([rng.uniform(0, 2, 5000), rng.uniform(-1, 1, 5000), np.full(5000, -0.05)])
    points = np.concatenate([table, cube, other, floor])
    colours = np.zeros((len(points), 3), np.uint8)
    colours[len(table):len(table) + len(cube)] = [200, 30, 30]
    return points, colours, np.array([0.6, 0.1, 0.53])


def test_segmentation_finds_the_object_nearest_the_gripper() -> None:
    rng = np.random.default_rng(1)
    points, colours, centre = _tabletop_scene(rng)
    found = segment_nearest_object(points, colours, np.array([0.6, 0.12, 0.6]), rng)
    assert found is not None and found.clusters == 2
    assert np.linalg.norm(found.centroid - centre) < 0.01
    assert (found.colours == [200, 30, 30]).all(axis=1).mean() > 0.95
    assert segment_nearest_object(points, colours, np.array([0.6, 0.9, 1.2]), rng) is None  # nothing near


def test_self_filter_removes_the_gripper_but_keeps_what_it_holds() -> None:
    palm = (np.array([0.5, 0.0, 0.8]), Rotation.from_euler("y", 90, degrees=True).as_quat())  # pointing down
    robot, keep = gripper_filter_boxes("l", gap=0.06)
    finger = np.array([[0.5, 0.04, 0.8 - 0.16]])  # beside the grasp region, on a pad
    held = np.array([[0.5, 0.0, 0.8 - 0.17]])  # between the pads
    wrist = np.array([[0.5, 0.0, 0.85]])
    mask = self_filter(np.concatenate([finger, held, wrist]), robot, keep, {"l_gripper_palm_link": palm})
    assert mask.tolist() == [False, True, False]


def test_kinect_noise_grows_with_distance_and_limits_range() -> None:
    rng = np.random.default_rng(0)
    near, far = np.full((100, 100), 1.0), np.full((100, 100), 3.0)
    assert np.nanstd(kinect_depth_noise(near, rng)) < np.nanstd(kinect_depth_noise(far, rng))
    assert np.isnan(kinect_depth_noise(np.full((2, 2), 0.3), rng)).all()
    assert np.isnan(kinect_depth_noise(np.full((2, 2), 4.5), rng)).all()


def test_sections_cover_the_table_in_two_rows_of_three() -> None:
    sections = table_sections()
    assert [s.number for s in sections] == [1, 2, 3, 4, 5, 6]
    assert section_at(*sections[0].centre) == 1 and section_at(*sections[5].centre) == 6
    assert sections[0].centre[1] > sections[2].centre[1]  # 1 is on the robot's left
    assert sections[0].centre[0] < sections[3].centre[0]  # 1-3 nearest the robot
    assert section_at(5.0, 0.0) is None


def test_tf_buffer_composes_chains() -> None:
    buffer = TfBuffer()

    def tf(parent: str, child: str, xyz: list[float], quat: list[float]) -> dict[str, object]:
        return {"header": {"frame_id": parent}, "child_frame_id": child,
                "transform": {"translation": dict(zip("xyz", xyz)), "rotation": dict(zip("xyzw", quat))}}

    quarter = Rotation.from_euler("z", 90, degrees=True).as_quat().tolist()
    buffer.add_message({"transforms": [tf("base_link", "torso", [0, 0, 1], [0, 0, 0, 1]), tf("torso", "hand", [1, 0, 0], quarter)]})
    position, orientation = buffer.lookup("base_link", "hand")
    assert np.allclose(position, [1, 0, 1]) and np.allclose(Rotation.from_quat(orientation).as_euler("xyz")[2], np.pi / 2)
    back, _ = buffer.lookup("hand", "base_link")
    assert np.allclose(back, [0, 1, -1], atol=1e-9)
    assert buffer.lookup("base_link", "nowhere") is None


def test_point_cloud2_round_trip_and_pose_validation() -> None:
    points = np.array([[0.1, 0.2, 0.3], [1, 2, 3]], dtype=float)
    colours = np.array([[1, 2, 3], [250, 128, 0]], dtype=np.uint8)
    back_points, back_colours = read_point_cloud2(point_cloud2("cam", points, colours, 0.0))
    assert np.allclose(back_points, points) and (back_colours == colours).all()
    with pytest.raises(ValueError, match="NaN"):
        read_pose_stamped({"pose": {"position": {"x": float("nan"), "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}})
    with pytest.raises(ValueError, match="zero length"):
        read_pose_stamped({"pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 0}}})
    frame, _, orientation = read_pose_stamped({"header": {"frame_id": "/base_link"},
                                               "pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 2}}})
    assert frame == "base_link" and np.allclose(orientation, [0, 0, 0, 1])


def test_the_grant_gate_reads_the_backends_answer() -> None:
    """On connect: an ended session refuses (and is remembered), live and never-issued MACs pass, and a
    MAC the backend vouched for that later answers 404 had its session deleted."""
    import httpx

    from robot_bridge.auth import Grant
    from robot_bridge.session_watch import SessionGate

    gate = SessionGate("http://backend.invalid", "token")

    def mac(rand: str) -> Grant:
        return Grant(client="10.0.0.7", dest="robot:1", rand=rand, level="control", t=0, end=2**40)

    ended = gate._judge_check(mac("a"), httpx.Response(200, json={"id": 3, "status": "ended",
                                                                   "end_reason": "ended_by_researcher"}))
    assert ended is not None and "has ended (a researcher ended it)" in ended
    assert "a" in gate._ended
    assert gate._judge_check(mac("b"), httpx.Response(200, json={"id": 3, "status": "live"})) is None
    assert gate._judge_check(mac("c"), httpx.Response(404, json={"detail": "no such MAC"})) is None
    assert "c" in gate._unissued
    assert gate._judge_check(mac("d"), httpx.Response(503, json={"detail": "busy"})) is None
    deleted = gate._judge_check(mac("b"), httpx.Response(404, json={"detail": "no such MAC"}))
    assert deleted is not None and "deleted" in deleted


@pytest.mark.parametrize(("field", "value", "why"), [
    ("rand", "ab\ud800cd", "unpaired surrogate"),
    ("mac", "\udfff" * 128, "unpaired surrogate"),
    ("client", "x" * 1_000_000, "longer than"),
    ("level", {"nested": {"deeper": [1, 2]}}, "not a string"),
    ("dest", ["robot:1"], "not a string"),
    ("t", {"secs": {"secs": 3}}, "epoch seconds"),
    ("end", 10**400, "epoch seconds"),
    ("end", "9" * 5000, "epoch seconds"),
    ("t", "1e400", "epoch seconds"),
    ("end", True, "epoch seconds"),
])
def test_hostile_auth_fields_get_plain_refusals(field: str, value: object, why: str) -> None:
    now = int(time.time())
    message: dict[str, object] = {"mac": "0" * 128, "client": "10.0.0.7", "dest": "robot:1", "rand": "r1", "t": now,
                                  "level": "control", "end": now + 60}
    message[field] = value
    with pytest.raises(AuthError, match=why):
        verify_auth(message, "secret", "1", now)


def test_refusals_quote_client_text_short_and_in_ascii() -> None:
    now = int(time.time())
    message = {"mac": "0" * 128, "client": "c", "dest": "robot:1", "rand": "r", "t": now, "end": now + 60,
               "level": "é" * 200}
    with pytest.raises(AuthError) as refused:
        verify_auth(message, "secret", "1", now)
    assert str(refused.value).isascii() and len(str(refused.value)) < 400


def test_the_default_allow_list_is_what_the_interface_publishes() -> None:
    """The topics the teleop page (frontend/src/teleop/commands.ts) and the bots publish, and /relay/*."""
    from robot_bridge.config import BridgeConfig, TopicNames

    allowed = BridgeConfig(robot_id="1", secret="s").publish_allow_list()
    assert set(allowed) == {"/l_arm_pose_goal", "/r_arm_pose_goal", "/l_gripper_controller/command",
                            "/r_gripper_controller/command", "/head_traj_controller/command", "/relay/*"}
    renamed = BridgeConfig(robot_id="1", secret="s", topics=TopicNames(head_command="/head/command"))
    assert "/head/command" in renamed.publish_allow_list()
    assert BridgeConfig(robot_id="1", secret="s", controller_topics=("*",)).publish_allow_list() == ("*",)
