"""kind=ros: the bridge as an authenticating proxy, tested against a second simulated robot upstream."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import roslibpy
from bridge_fake_backend import TOKEN, FakeBackend
from bridge_helpers import (
    BASE_LINK_Z,
    ROBOT_ID,
    SECRET,
    LoopThread,
    grant,
    pick_up_fruit,
    recv_json,
    recv_until,
    roslibpy_client,
    wait_for,
)
from websockets.sync.client import connect

from robot_bridge.app import Bridge
from robot_bridge.config import BridgeConfig
from robot_bridge.pcd import read_pcd

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]
UPSTREAM_SECRET = "upstream-secret!"


class ProxyFixture:
    def __init__(self, loop: LoopThread, upstream: Bridge, proxy: Bridge, backend: FakeBackend) -> None:
        self.loop, self.upstream, self.proxy, self.backend = loop, upstream, proxy, backend
        self.url = f"ws://127.0.0.1:{proxy.port}"


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ProxyFixture]:
    backend = FakeBackend()
    loop = LoopThread()
    upstream = Bridge(BridgeConfig(robot_id="upstream-pr2", secret=UPSTREAM_SECRET, port=0, seed=5,
                                   spool_dir=tmp_path_factory.mktemp("upstream-spool")))
    upstream_port = loop.run(upstream.start(), timeout=90)
    proxy = Bridge(BridgeConfig(robot_id=ROBOT_ID, secret=SECRET, port=0, kind="ros",
                                upstream_url=f"ws://127.0.0.1:{upstream_port}", upstream_secret=UPSTREAM_SECRET,
                                upstream_robot_id="upstream-pr2", backend_url=backend.url, robot_token=TOKEN,
                                spool_dir=tmp_path_factory.mktemp("proxy-spool"), upload_retry_initial_s=0.1, seed=1))
    loop.run(proxy.start(), timeout=30)
    assert wait_for(lambda: proxy.proxy.link.connected.is_set(), timeout=10)
    yield ProxyFixture(loop, upstream, proxy, backend)
    loop.run(proxy.stop(), timeout=30)
    loop.run(upstream.stop(), timeout=30)
    loop.close()
    backend.close()


@pytest.fixture()
def ros(pair: ProxyFixture) -> Iterator[roslibpy.Ros]:
    assert wait_for(lambda: pair.proxy.server is not None and pair.proxy.server.controller is None, timeout=10)
    client = roslibpy_client(pair.proxy.port, grant("control"), lambda: pair.proxy.server.controller is not None)
    yield client
    client.close()
    wait_for(lambda: pair.proxy.server is not None and pair.proxy.server.controller is None)


def test_proxy_lists_robot_and_bridge_topics_and_streams_frames(pair: ProxyFixture, ros: roslibpy.Ros) -> None:
    topics = ros.get_topics()
    assert "/joint_states" in topics and "/head_mount_kinect/rgb/image_raw/compressed" in topics
    assert "/crowdgrasp/grasp_events" in topics
    assert "/crowdgrasp/label_grasp" in ros.get_services()
    frames: list[dict[str, Any]] = []
    camera = roslibpy.Topic(ros, "/head_mount_kinect/rgb/image_raw/compressed", "sensor_msgs/CompressedImage")
    camera.subscribe(frames.append)
    assert wait_for(lambda: len(frames) >= 2, timeout=10)
    camera.unsubscribe()


def test_proxy_checks_the_mac_and_watch_level(pair: ProxyFixture) -> None:
    with connect(pair.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("control", secret=UPSTREAM_SECRET)))  # the robot's secret is not the bridge's
        assert "does not verify" in recv_json(ws)["msg"]
    with connect(pair.url, open_timeout=5) as ws:
        ws.send(json.dumps(grant("watch")))
        ws.send(json.dumps({"op": "advertise", "id": "a", "topic": "/l_arm_pose_goal", "type": "geometry_msgs/PoseStamped"}))
        assert "only watch" in recv_json(ws)["msg"]
        ws.send(json.dumps({"op": "subscribe", "id": "s", "topic": "/joint_states"}))
        message = recv_until(ws, lambda m: m.get("op") == "publish", timeout=5)
        assert "l_gripper_joint" in message["msg"]["name"]


def test_grasp_through_the_proxy_is_recorded_from_the_robots_topics(pair: ProxyFixture, ros: roslibpy.Ros) -> None:
    world = pair.upstream.world
    index = pick_up_fruit(world, ros).index
    answer = roslibpy.Service(ros, "/crowdgrasp/label_grasp", "crowdgrasp/LabelGrasp").call(
        roslibpy.ServiceRequest({"label": "fruit"}), timeout=5)
    assert 1 <= answer["highlighted_section"] <= 6
    assert wait_for(lambda: len(pair.backend.records) == 1, timeout=10)
    record = next(iter(pair.backend.records.values()))
    points, _ = read_pcd(record["cloud"])
    held = np.asarray(world.latest.object_poses[index][0]) - [0, 0, BASE_LINK_Z]
    assert record["metadata"]["raw_label"] == "fruit" and record["metadata"]["success"] is True
    assert len(points) > 100 and np.linalg.norm(points.mean(axis=0)[:2] - held[:2]) < 0.05
