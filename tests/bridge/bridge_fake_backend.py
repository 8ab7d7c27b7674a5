"""A small HTTP server standing in for the backend's grasp endpoints; it enforces the contract."""

from __future__ import annotations

import json
import threading
import uuid
from email.parser import BytesParser
from email.policy import HTTP
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

TOKEN = "robot-token-123"
METADATA_KEYS = {
    "captured_at": str, "raw_label": (str, type(None)), "sensor_frame": str, "camera_pose": dict, "gripper_pose": dict,
    "finger_forces": dict, "success": bool, "lift_height": (int, float), "placement_section": (int, type(None)),
    "placement_hit": (bool, type(None)), "arm": str,
}


class FakeBackend:
    """``records`` by id; ``fail_next`` makes the next N requests answer 503; ``lose_next_answer`` stores then drops."""

    def __init__(self) -> None:
        self.records: dict[int, dict[str, Any]] = {}
        self.by_key: dict[str, int] = {}
        self.requests: list[tuple[str, str, int]] = []
        self.fail_next = 0
        self.lose_next_answer = 0
        self.lock = threading.Lock()
        # MACs (by rand) whose session GET /api/v1/robot/grants/{rand} reports as ended
        self.ended_grants: set[str] = set()
        backend = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                return

            def _reply(self, status: int, body: dict[str, Any]) -> None:
                # logged before the answer goes: a client that acts on the answer at once (a test reading
                # ``requests``) must find it there, even when this thread is descheduled after the write
                backend.requests.append((self.command, self.path, status))
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _body(self) -> bytes:
                return self.rfile.read(int(self.headers.get("Content-Length", "0")))

            def _authorised(self) -> bool:
                if self.headers.get("Authorization") != f"Bearer {TOKEN}":
                    self._reply(401, {"detail": "bad robot token"})
                    return False
                return True

            def do_GET(self) -> None:  # noqa: N802 - http.server's naming
                if not self._authorised():
                    return
                rand = self.path.rsplit("/", 1)[-1]
                if self.path.startswith("/api/v1/robot/grants/") and rand in backend.ended_grants:
                    self._reply(200, {"id": 1, "status": "ended"})
                else:
                    self._reply(404, {"detail": "this backend issued no such MAC for this robot"})

            def do_POST(self) -> None:  # noqa: N802 - http.server's naming
                body = self._body()
                if not self._authorised():
                    return
                with backend.lock:
                    if backend.fail_next:
                        backend.fail_next -= 1
                        self._reply(503, {"detail": "backend down"})
                        return
                if self.path != "/api/v1/grasps":
                    self._reply(404, {"detail": "not found"})
                    return
                key = self.headers.get("Idempotency-Key", "")
                try:
                    uuid.UUID(key, version=4)
                except ValueError:
                    self._reply(422, {"detail": "Idempotency-Key must be a uuid4"})
                    return
                message = BytesParser(policy=HTTP).parsebytes(
                    f"Content-Type: {self.headers['Content-Type']}\r\n\r\n".encode() + body)
                parts = {part.get_param("name", header="content-disposition"): part.get_payload(decode=True)
                         for part in message.iter_parts()}
                if set(parts) != {"cloud", "metadata"}:
                    self._reply(422, {"detail": f"fields {sorted(parts)}"})
                    return
                metadata = json.loads(parts["metadata"])
                for name, kind in METADATA_KEYS.items():
                    if name not in metadata or not isinstance(metadata[name], kind):
                        self._reply(422, {"detail": f"metadata.{name} missing or mistyped"})
                        return
                cloud = parts["cloud"]
                if b"FIELDS x y z rgb" not in cloud[:400] or b"DATA binary" not in cloud[:400]:
                    self._reply(422, {"detail": "cloud is not a binary x y z rgb PCD"})
                    return
                with backend.lock:
                    if key in backend.by_key:
                        status, record_id = 200, backend.by_key[key]
                    else:
                        status, record_id = 201, len(backend.records) + 1
                        backend.by_key[key] = record_id
                        backend.records[record_id] = {"metadata": metadata, "cloud": cloud, "key": key}
                    if backend.lose_next_answer:
                        backend.lose_next_answer -= 1
                        backend.requests.append(("POST", self.path, -1))
                        self.connection.close()  # stored, but the answer never arrives
                        return
                self._reply(status, {"id": record_id})

            def do_PATCH(self) -> None:  # noqa: N802
                body = self._body()
                if not self._authorised():
                    return
                try:
                    record_id = int(self.path.rsplit("/", 1)[1])
                    record = backend.records[record_id]
                except (ValueError, KeyError):
                    self._reply(404, {"detail": "no such grasp"})
                    return
                fields = json.loads(body)
                if set(fields) - {"placement_section", "placement_hit", "raw_label"}:
                    self._reply(403, {"detail": "robot may only patch placement and label"})
                    return
                record["metadata"].update(fields)
                self._reply(200, {"id": record_id})

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
