"""The render process: its own pybullet client draws snapshots, so physics never waits on pixels.

pybullet holds the GIL while rendering, so frames are drawn in a separate process that rebuilds
the same scene and poses it from each snapshot; JPEG encoding happens there too.
"""

from __future__ import annotations

import asyncio
import io
import logging
import multiprocessing.connection
import os
import socket
import subprocess
import sys
import threading
from typing import Any

import numpy as np

from robot_bridge.sim.scene import SceneSpec
from robot_bridge.sim.state import Snapshot

log = logging.getLogger(__name__)
RENDER_TIMEOUT_S = 20.0


def _serve(spec: SceneSpec, connection: multiprocessing.connection.Connection) -> None:
    import pybullet as p
    from PIL import Image

    from robot_bridge.sim.cameras import CAMERAS, linear_depth, view_and_projection
    from robot_bridge.sim.scene import build_scene, set_highlight

    client = p.connect(p.DIRECT)
    scene = build_scene(client, spec, with_floor=False)
    movable = [j for j in range(p.getNumJoints(scene.robot, physicsClientId=client))
               if p.getJointInfo(scene.robot, j, physicsClientId=client)[2] != p.JOINT_FIXED]
    highlighted: list[int | None] = [None]

    def pose_world(snapshot: Snapshot) -> None:
        for joint in movable:
            p.resetJointState(scene.robot, joint, snapshot.joint_positions[joint], physicsClientId=client)
        for body, (position, orientation) in zip(scene.objects, snapshot.object_poses):
            p.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=client)
        if snapshot.highlighted_section != highlighted[0]:
            set_highlight(scene, snapshot.highlighted_section)
            highlighted[0] = snapshot.highlighted_section

    def draw(camera_name: str, width: int, height: int, snapshot: Snapshot, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        camera = CAMERAS[camera_name]
        pose_world(snapshot)
        link = scene.links[camera.optical_frame]
        state = p.getLinkState(scene.robot, link, computeForwardKinematics=True, physicsClientId=client)
        view, projection = view_and_projection(camera, (state[4], state[5]), width, height)
        flags = p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth_buffer, _ = p.getCameraImage(width, height, view, projection, renderer=p.ER_TINY_RENDERER,
                                                       flags=flags, physicsClientId=client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        metres = linear_depth(np.asarray(depth_buffer, dtype=np.float32).reshape(height, width), camera) if depth else None
        return rgb, metres

    while True:
        try:
            request = connection.recv()
        except EOFError:
            return
        kind = request[0]
        try:
            if kind == "stop":
                return
            if kind == "jpeg":
                _, camera_name, width, height, quality, snapshot = request
                rgb, _ = draw(camera_name, width, height, snapshot, depth=False)
                buffer = io.BytesIO()
                Image.fromarray(rgb).save(buffer, format="JPEG", quality=quality)
                connection.send(("ok", buffer.getvalue()))
            elif kind == "rgbd":
                _, camera_name, width, height, snapshot = request
                connection.send(("ok", draw(camera_name, width, height, snapshot, depth=True)))
            else:
                connection.send(("error", f"unknown request {kind}"))
        except Exception as exc:  # noqa: BLE001 - report to the caller, keep serving
            connection.send(("error", repr(exc)))


class Renderer:
    """Front end of the render process; requests are serialised (one process, one frame at a time).

    The process is a fresh interpreter (``python -m robot_bridge.sim.render FD``) talking over a
    socket pair: forking a threaded process is unsafe, and multiprocessing's spawn would re-import
    whatever ``__main__`` started the bridge.
    """

    def __init__(self, spec: SceneSpec) -> None:
        parent, child = socket.socketpair()
        self._process = subprocess.Popen(
            [sys.executable, "-m", "robot_bridge.sim.render", str(child.fileno())], pass_fds=(child.fileno(),),
        )
        child.close()
        self._connection = multiprocessing.connection.Connection(os.dup(parent.fileno()))
        parent.close()
        self._lock = threading.Lock()
        self._connection.send(spec)

    def _request(self, request: tuple[Any, ...]) -> Any:
        with self._lock:
            try:
                self._connection.send(request)
                if not self._connection.poll(RENDER_TIMEOUT_S):
                    raise RuntimeError(f"no frame within {RENDER_TIMEOUT_S:.0f} s")
                status, value = self._connection.recv()
            except (EOFError, OSError) as exc:
                raise RuntimeError(f"render process is gone ({exc!r})") from exc
        if status != "ok":
            raise RuntimeError(f"render process: {value}")
        return value

    def jpeg(self, camera: str, width: int, height: int, snapshot: Snapshot, quality: int = 80) -> bytes:
        return self._request(("jpeg", camera, width, height, quality, snapshot))

    def rgbd(self, camera: str, width: int, height: int, snapshot: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        return self._request(("rgbd", camera, width, height, snapshot))

    async def jpeg_async(self, camera: str, width: int, height: int, snapshot: Snapshot, quality: int = 80) -> bytes:
        return await asyncio.to_thread(self.jpeg, camera, width, height, snapshot, quality)

    async def rgbd_async(self, camera: str, width: int, height: int, snapshot: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        return await asyncio.to_thread(self.rgbd, camera, width, height, snapshot)

    def close(self) -> None:
        try:
            with self._lock:
                self._connection.send(("stop",))
        except (BrokenPipeError, OSError):
            pass
        try:
            self._process.wait(5)
        except subprocess.TimeoutExpired:
            self._process.terminate()
            self._process.wait(2)
        self._connection.close()


def main() -> None:
    connection = multiprocessing.connection.Connection(int(sys.argv[1]))
    spec = connection.recv()
    _serve(spec, connection)


if __name__ == "__main__":
    main()
