"""A simulated robot's bridge with a participant on it, in a process of its own that a fault test can
SIGKILL: ``python -m tests.faults.bridge_session CONFIG_JSON``.

It starts the bridge, authenticates a roslibpy participant with the MAC in the config, picks up a fruit
and prints ``captured <grasp id> <points>``; on a ``label`` line from stdin it labels the grasp and prints
``labelled <answer>``; then it waits to be killed."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import roslibpy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridge"))
from bridge_helpers import LoopThread, pick_up_fruit, roslibpy_client  # noqa: E402

from robot_bridge.app import Bridge  # noqa: E402
from robot_bridge.config import BridgeConfig  # noqa: E402


def main(config: dict) -> None:
    loop = LoopThread()
    bridge = Bridge(BridgeConfig(robot_id=str(config["robot_id"]), secret=config["secret"], port=config["port"],
                                 backend_url=config["backend_url"], robot_token=config["token"],
                                 spool_dir=Path(config["spool_dir"]), seed=3, upload_retry_initial_s=0.2))
    loop.run(bridge.start(), timeout=90)
    ros = roslibpy_client(bridge.port, {"op": "auth", **config["auth"]}, lambda: bridge.server.controller is not None)
    pickup = pick_up_fruit(bridge.world, ros)
    captured = next(e for e in pickup.events if e["type"] == "captured")
    print("captured", captured["grasp_id"], captured["points"], flush=True)
    assert sys.stdin.readline().strip() == "label"
    label = roslibpy.Service(ros, "/crowdgrasp/label_grasp", "crowdgrasp/LabelGrasp")
    answer = label.call(roslibpy.ServiceRequest({"label": config["label"]}), timeout=5)
    print("labelled", json.dumps(dict(answer)), flush=True)
    while True:
        time.sleep(60)


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
