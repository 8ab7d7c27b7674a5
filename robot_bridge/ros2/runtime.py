"""One rclpy context and node of the bridge, spun on its own thread, with hand-offs to asyncio.

The bridge's protocol server runs on an asyncio loop; rclpy calls its callbacks from its executor.
Neither may block the other: rclpy callbacks hand their work to the loop with ``call_in_loop``, and
coroutines run rclpy's blocking calls (creating entities, graph queries) on a worker thread with
``await run(fn)``.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, TypeVar

from robot_bridge.ros2.probe import spin_until_shutdown

if TYPE_CHECKING:
    import rclpy.node

log = logging.getLogger(__name__)
T = TypeVar("T")

INSTALL_HINT = "pip install 'crowdgrasp[ros2]' (the ros-rclpy, ros-rmw-fastrtps-cpp and ros-*-msgs wheels, Python 3.11)"


def require_rclpy() -> None:
    """Raise RuntimeError saying what to install when rclpy or its Fast DDS middleware cannot load."""
    try:
        import rclpy  # noqa: F401
        from rclpy.impl.implementation_singleton import rclpy_implementation  # noqa: F401
    except (ImportError, OSError) as exc:  # OSError: librmw_fastrtps_cpp.so missing or broken
        raise RuntimeError(f"ROS 2 support is not installed: {INSTALL_HINT} ({exc})") from exc


def default_domain_id() -> int:
    """``$ROS_DOMAIN_ID`` if set (as every ROS 2 tool reads it), else 0."""
    value = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(value) if value.isdigit() else 0


class Ros2Runtime:
    """One rclpy Context and Node (own context, domain id), spun by an executor on its own thread."""

    def __init__(self, node_name: str, *, domain_id: int | None = None, namespace: str = "") -> None:
        if domain_id is not None and not 0 <= domain_id <= 232:
            raise ValueError(f"ROS 2 domain id must be 0..232, not {domain_id}")
        self.node_name = node_name
        self.namespace = namespace
        self.domain_id = default_domain_id() if domain_id is None else domain_id
        self.loop: asyncio.AbstractEventLoop | None = None
        self._node: Any = None
        self._context: Any = None
        self._executor: Any = None
        self._spin_thread: threading.Thread | None = None
        # rclpy's entity creation and graph queries are short but blocking: one worker thread keeps
        # them off the event loop and in order (a subscription is created before it is destroyed)
        self._workers = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"ros2-{node_name}")
        self._stopped = False

    @property
    def node(self) -> rclpy.node.Node:
        """The bridge's node; valid between ``start()`` and ``stop()``."""
        if self._node is None:
            raise RuntimeError(f"Ros2Runtime {self.node_name!r} is not started")
        return self._node

    @property
    def executor(self) -> Any:
        """The rclpy executor spinning the node (for rclpy Futures that must wake it)."""
        return self._executor

    @property
    def started(self) -> bool:
        return self._node is not None

    @property
    def spinning(self) -> bool:
        """The executor thread runs (callbacks from DDS are delivered)."""
        return self._spin_thread is not None and self._spin_thread.is_alive()

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Create the context and node on ``domain_id`` and start the spin thread."""
        require_rclpy()
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        if self._node is not None:
            return
        os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        self.loop = loop
        context = Context()
        rclpy.init(context=context, domain_id=self.domain_id)
        try:
            node = rclpy.create_node(self.node_name, namespace=self.namespace or None, context=context,
                                     start_parameter_services=False)
        except Exception:
            context.try_shutdown()
            raise
        # One thread is enough: every callback only hands its message to the asyncio loop, and a service
        # a browser provides is served by a coroutine that waits without holding the thread. rclpy's
        # MultiThreadedExecutor took 40% of a core for the sim's 100 Hz joint states alone (11% this way)
        # and starved the event loop of the GIL: /tf fell to 7-12 Hz of its 20 on a busy machine.
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        self._context, self._node, self._executor = context, node, executor
        self._spin_thread = threading.Thread(target=self._spin, name=f"ros2-spin-{self.node_name}", daemon=True)
        self._spin_thread.start()
        log.info("ROS 2 node %s started on domain %d (discovery range %s)", node.get_fully_qualified_name(),
                 self.domain_id, os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "default"))

    def _spin(self) -> None:
        spin_until_shutdown(self._executor, self.node_name, lambda: self._stopped)

    def stop(self) -> None:
        """Destroy the node and the context; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        executor, node, context = self._executor, self._node, self._context
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if self._spin_thread is not None:
            self._spin_thread.join(timeout=5.0)
        if node is not None:
            node.destroy_node()
        if context is not None:
            context.try_shutdown()
        self._workers.shutdown(wait=True, cancel_futures=True)
        self._node = None
        log.info("ROS 2 node %s stopped", self.node_name)

    def call_in_loop(self, fn: Callable[..., None], *args: Any) -> None:
        """From an rclpy callback: run ``fn(*args)`` on the asyncio loop (dropped once it has closed)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop closed between the check and the call
            pass

    async def run(self, fn: Callable[[], T]) -> T:
        """Run a blocking rclpy call ``fn()`` on the runtime's worker thread without blocking asyncio."""
        if self._stopped:
            raise RuntimeError(f"Ros2Runtime {self.node_name!r} is stopped")
        return await asyncio.get_running_loop().run_in_executor(self._workers, fn)
