"""The stage from the outside: started as the README says, driven by a client written from
docs/protocol.md alone (zenoh, json and struct; nothing of nanoalign imported)."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parents[2]
NANOALIGN = str(Path(sys.executable).with_name("nanoalign"))


class Client:
    """Keeps the newest state, every event and the newest frame header; waits with deadlines."""

    def __init__(self, port: int, station: str = "sim1"):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.s = zenoh.open(conf)
        self.root = f"nanoalign/{station}"
        self.src = f"outside-{os.getpid()}-{time.time_ns() % 10**8}"
        self.cond = threading.Condition()
        self.state: dict | None = None
        self.events: list[dict] = []
        self.frame: tuple | None = None
        self.alive = False
        self.seq = 0
        self.key = os.urandom(16).hex()  # given to the stage in the claim; signs our commands
        self.pub = self.s.declare_publisher(f"{self.root}/stage/cmd")
        self.subs = [self.s.declare_subscriber(f"{self.root}/stage/state", lambda x: self._put("state", json.loads(x.payload.to_bytes()))),
                     self.s.declare_subscriber(f"{self.root}/stage/event", lambda x: self._put("event", json.loads(x.payload.to_bytes()))),
                     self.s.declare_subscriber(f"{self.root}/camera/frame", self._on_frame),
                     self.s.liveliness().declare_subscriber(f"{self.root}/stage/alive", lambda x: self._put(
                         "alive", x.kind == zenoh.SampleKind.PUT), history=True)]

    def _put(self, what: str, value) -> None:
        with self.cond:
            if what == "event":
                self.events.append(value)
            else:
                setattr(self, what, value)
            self.cond.notify_all()

    def _on_frame(self, sample) -> None:
        b = sample.payload.to_bytes()
        header = struct.unpack_from("<4sHHQQIIII", b)
        assert len(b) == 40 + header[7] * header[6]
        self._put("frame", header)

    def wait(self, pred, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not (v := pred()):
                left = deadline - time.monotonic()
                assert left > 0, f"timed out waiting for {what}"
                self.cond.wait(left)
            return v

    def send(self, op: str, **kw) -> int:
        self.seq += 1
        cmd = {"v": 3, "type": "cmd", "seq": self.seq, "op": op, "src": self.src, "stamp_ns": time.time_ns(), **kw}
        # the signature, as docs/protocol.md gives it: HMAC-SHA256 over src|seq|op|vx|vy|on_s|ttl_s|stamp_ns
        nums = [f"{float(cmd.get(k, d)) + 0.0:.9f}" for k, d in (("vx", 0), ("vy", 0), ("on_s", 0.01), ("ttl_s", 0.1))]
        text = "|".join([cmd["src"], str(cmd["seq"]), op, *nums, str(cmd["stamp_ns"])])
        cmd["mac"] = hmac.new(bytes.fromhex(self.key), text.encode(), hashlib.sha256).hexdigest()[:32]
        self.pub.put(json.dumps(cmd).encode())
        return self.seq

    def get(self, key: str, payload: dict | None = None) -> dict:
        replies = list(self.s.get(f"{self.root}/{key}", payload=json.dumps(payload).encode() if payload else None,
                                  timeout=5.0))
        assert replies and replies[0].ok is not None, replies
        return json.loads(replies[0].ok.payload.to_bytes())

    def event(self, pred, what: str) -> dict:
        return self.wait(lambda: next((e for e in self.events if pred(e)), None), 5.0, what)

    def close(self) -> None:
        self.s.close()


def test_a_client_from_the_protocol_page_alone(tmp_path) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    stage = subprocess.Popen([NANOALIGN, "stage", "--config", str(ROOT / "configs/sim.toml"), "--listen",
                              f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    c = Client(port)
    try:
        c.wait(lambda: c.alive and c.state, 30.0, "the stage's token and a state")
        info = c.get("stage/info")
        assert info["v"] == 3 and info["kind"] == "simulated" and info["um_per_count"] == 0.02
        # frames: the 40-byte header, magic and version
        magic, version, fmt, _, _, w, h, stride, _ = c.wait(lambda: c.frame, 5.0, "a frame")
        assert (magic, version, fmt, w, h, stride) == (b"NAFR", 3, 0, 768, 494, 768)
        # motion before claiming: refused, naming the reason
        seq = c.send("pulse", vx=0.5)
        ev = c.event(lambda e: e["kind"] == "rejected" and e["cmd_seq"] == seq and e["src"] == c.src, "a refusal")
        assert ev["reason"] == "not the owner"
        # claim: token first, then the query
        token = c.s.liveliness().declare_token(f"{c.root}/stage/owner/{c.src}")
        lease = c.get("stage/claim", {"v": 3, "type": "claim", "src": c.src, "key": c.key, "stamp_ns": time.time_ns()})
        assert lease["type"] == "lease" and lease["granted"] and lease["owner"] == c.src
        c.wait(lambda: c.state["owner"] == c.src, 5.0, "a state naming us the owner")
        seq = c.send("pulse", vx=1.0, vy=-1.0)
        st = c.wait(lambda: c.state if c.state["cmd_seq"] >= seq and c.state["output_v"] == [0.0, 0.0] else None,
                    5.0, "the pulse confirmed")
        assert st["pulses"] >= 1
        # a jog held, then stopped by the dead-man when not refreshed
        seq = c.send("jog", vx=0.3, ttl_s=0.1)
        c.event(lambda e: e["kind"] == "deadman" and e["cmd_seq"] == seq, "the dead-man")
        assert c.state["output_v"] == [0.0, 0.0] or c.wait(lambda: c.state["output_v"] == [0.0, 0.0], 5.0, "0 V")
        # giving the token back releases the lease
        seq = c.send("jog", vx=0.3, ttl_s=5.0)
        c.wait(lambda: c.state["output_v"] == [0.3, 0.0], 5.0, "jogging")
        token.undeclare()
        c.wait(lambda: c.state["output_v"] == [0.0, 0.0] and c.state["owner"] == "", 5.0, "0 V and no owner")
    finally:
        c.close()
        os.kill(stage.pid, signal.SIGTERM)
        out, _ = stage.communicate(timeout=15)
    assert stage.returncode == 0 and "stopped at 0 V" in out
