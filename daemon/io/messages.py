"""Wire messages, encoded and decoded in one place (protocol version 3; see docs/protocol.md).

Small messages are UTF-8 JSON objects with ``"v": 3`` and a ``"type"``; frames are a 40-byte
little-endian header followed by the raw pixels. Every message carries a sequence number and
``stamp_ns``, its time of validity (the sender's CLOCK_REALTIME in ns). ``decode_*`` functions
validate everything and raise ``ProtocolError`` naming the bad field: a malformed message
changes nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import struct
import time
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any

import numpy as np

from daemon.errors import ProtocolError, RequestRefused
from daemon.io.keys import PROTOCOL_VERSION

COMMAND_OPS = ("pulse", "jog", "stop", "home")
MAX_TTL_S = 10.0


def _obj(payload: bytes | str, expected_type: str | tuple[str, ...]) -> dict[str, Any]:
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"not a JSON message: {exc}") from exc
    if not isinstance(obj, dict):
        raise ProtocolError(f"expected a JSON object, got {type(obj).__name__}")
    if obj.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"v = {obj.get('v')!r}: expected protocol version {PROTOCOL_VERSION}")
    types = (expected_type,) if isinstance(expected_type, str) else expected_type
    if obj.get("type") not in types:
        raise ProtocolError(f"type = {obj.get('type')!r}: expected {' or '.join(types)}")
    return obj


def _int(obj: dict[str, Any], key: str, lo: int = 0) -> int:
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"{key} = {v!r}: expected an integer")
    if v < lo:
        raise ProtocolError(f"{key} = {v!r}: expected >= {lo}")
    return v


def _num(obj: dict[str, Any], key: str, lo: float | None = None, hi: float | None = None,
         default: float | None = None, lo_open: bool = False) -> float:
    if key not in obj and default is not None:
        return default
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProtocolError(f"{key} = {v!r}: expected a finite number")
    v = float(v)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ProtocolError(f"{key} = {v!r}: expected {'>' if lo_open else '>='} {lo}")
    if hi is not None and v > hi:
        raise ProtocolError(f"{key} = {v!r}: expected <= {hi}")
    return v


def _pair(obj: dict[str, Any], key: str, kind: type) -> tuple[Any, Any]:
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != 2:
        raise ProtocolError(f"{key} = {v!r}: expected an array of 2")
    for x in v:
        if kind is bool and not isinstance(x, bool):
            raise ProtocolError(f"{key} = {v!r}: expected 2 booleans")
        if kind is int and (isinstance(x, bool) or not isinstance(x, int)):
            raise ProtocolError(f"{key} = {v!r}: expected 2 integers")
        if kind is float and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
            raise ProtocolError(f"{key} = {v!r}: expected 2 finite numbers")
    return (kind(v[0]), kind(v[1]))


def fields_of(obj: Any) -> dict[str, Any]:
    """A flat dataclass's fields as a dict: ``dataclasses.asdict`` without its recursive deep copy
    (~50 µs for a state), for the messages whose fields are numbers, strings and tuples of them."""
    return dict(obj.__dict__)


def _dump(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# --------------------------------------------------------------------------------- command
@dataclass(frozen=True)
class StageCommand:
    """daemon -> stage.

    op: ``pulse`` drives (vx, vy) for ``on_s`` then returns to 0 V; ``jog`` holds (vx, vy)
    until ``ttl_s`` after receipt unless refreshed by another jog (the dead-man); ``stop``
    goes to 0 V now and drops queued pulses; ``home`` finds the scales' reference.
    A pulse not started within ``ttl_s`` of receipt expires unexecuted.
    ``src`` names the sender so that a restarted sender may begin its ``seq`` again; ``mac``
    signs the command with the key its sender gave the stage in its claim (``sign_command``):
    the stage takes a command as its owner's only with a valid signature.
    """

    seq: int
    op: str
    vx: float = 0.0
    vy: float = 0.0
    on_s: float = 0.010
    ttl_s: float = 0.1
    stamp_ns: int = 0
    src: str = ""
    mac: str = ""

    def __post_init__(self) -> None:
        # Validate on construction as well, so a bad command cannot even be built: the checks
        # of decode_command on the fields (a round trip through JSON cost ~0.16 ms a command)
        _command_fields(self.__dict__, 10.0)


def encode_command(cmd: StageCommand) -> bytes:
    d = fields_of(cmd)
    if any(isinstance(v, float) and not math.isfinite(v) for v in d.values()):
        raise ProtocolError(f"command {cmd!r}: non-finite value")
    if not d["mac"]:
        del d["mac"]
    return _dump({"v": PROTOCOL_VERSION, "type": "cmd", **d})


LEASE_KEY_HEX = 32  # a lease key: 16 random bytes, hex


def signed_text(cmd: StageCommand) -> str:
    """What a command's signature covers: ``src|seq|op|vx|vy|on_s|ttl_s|stamp_ns``, the numbers
    as fixed-point with 9 decimals (C's ``%.9f``; a negative zero counts as zero), so that any
    language reproduces it from the values it sent (docs/protocol.md)."""
    f = [f"{v + 0.0:.9f}" for v in (cmd.vx, cmd.vy, cmd.on_s, cmd.ttl_s)]
    return f"{cmd.src}|{cmd.seq}|{cmd.op}|{f[0]}|{f[1]}|{f[2]}|{f[3]}|{cmd.stamp_ns}"


def command_mac(key: str, cmd: StageCommand) -> str:
    """The signature of ``cmd`` under a lease key: the first 32 hex digits (128 bits) of
    HMAC-SHA256(key bytes, ``signed_text(cmd)``)."""
    return hmac.new(bytes.fromhex(key), signed_text(cmd).encode(), hashlib.sha256).hexdigest()[:32]


def sign_command(key: str, cmd: StageCommand) -> StageCommand:
    """``cmd`` with its ``mac`` under the lease key ``key``."""
    return replace(cmd, mac=command_mac(key, cmd))


def mac_valid(key: str, cmd: StageCommand) -> bool:
    return bool(key) and hmac.compare_digest(command_mac(key, cmd), cmd.mac)


def decode_command(payload: bytes | str, max_on_s: float = 10.0) -> StageCommand:
    vals = _command_fields(_obj(payload, "cmd"), max_on_s, wire=True)
    cmd = object.__new__(StageCommand)
    for k, v in vals.items():
        object.__setattr__(cmd, k, v)
    return cmd


_COMMAND_WIRE_FIELDS = frozenset({"v", "type", "seq", "op", "vx", "vy", "on_s", "ttl_s", "stamp_ns", "src", "mac"})


def _command_fields(o: dict[str, Any], max_on_s: float, wire: bool = False) -> dict[str, Any]:
    """A command's fields checked, from a decoded message (``wire``: no unknown field allowed)
    or from a StageCommand's own fields."""
    op = o.get("op")
    if op not in COMMAND_OPS:
        raise ProtocolError(f"op = {op!r}: expected one of {', '.join(COMMAND_OPS)}")
    src = o.get("src", "")
    if not isinstance(src, str) or len(src) > 64:
        raise ProtocolError(f"src = {src!r}: expected a string of at most 64 characters")
    mac = o.get("mac", "")
    if not isinstance(mac, str) or len(mac) > 64:
        raise ProtocolError(f"mac = {short(mac)}: expected a hex string of at most 64 characters")
    if wire:
        extra = sorted(set(o) - _COMMAND_WIRE_FIELDS)
        if extra:
            raise ProtocolError(f"unknown field {extra[0]!r} in command")
    return dict(
        seq=_int(o, "seq"),
        op=op,
        vx=_num(o, "vx", -1.0, 1.0, default=0.0),
        vy=_num(o, "vy", -1.0, 1.0, default=0.0),
        on_s=_num(o, "on_s", 0.0, max_on_s, default=0.010, lo_open=True),
        ttl_s=_num(o, "ttl_s", 0.0, MAX_TTL_S, default=0.1, lo_open=True),
        stamp_ns=_int(o, "stamp_ns") if "stamp_ns" in o else 0,
        src=src,
        mac=mac,
    )


# ----------------------------------------------------------------------------------- state
@dataclass(frozen=True)
class StageState:
    """stage -> all: what the stage reports, at ``state_rate_hz`` and after each command."""

    seq: int
    stamp_ns: int
    t_s: float  # stage's own clock since it started (s)
    counts: tuple[int, int]  # linear-scale counts from the reference mark
    um_per_count: float
    at_min: tuple[bool, bool]
    at_max: tuple[bool, bool]
    homed: bool
    output_v: tuple[float, float]  # drive voltages applied right now
    cmd_seq: int  # last executed command's seq (-1: none yet)
    pulses: int  # pulses (on-time quanta) executed since start
    fault: str = ""  # non-empty: the stage is in a fault state and holds 0 V
    owner: str = ""  # src of the sender holding the stage's lease ("" = none)
    #: when the output last came back to 0 V (ns, the first such state's stamp; 0 = never driven, or
    #: a stage that does not say): a frame exposed after it shows the stage at rest
    settled_ns: int = 0

    @property
    def position_um(self) -> tuple[float, float]:
        return (self.counts[0] * self.um_per_count, self.counts[1] * self.um_per_count)


def encode_state(s: StageState) -> bytes:
    d = fields_of(s)
    d["counts"], d["at_min"], d["at_max"], d["output_v"] = (
        list(s.counts), list(s.at_min), list(s.at_max), list(s.output_v))
    return _dump({"v": PROTOCOL_VERSION, "type": "state", **d})


def decode_state(payload: bytes | str) -> StageState:
    o = _obj(payload, "state")
    fault = o.get("fault", "")
    if not isinstance(fault, str):
        raise ProtocolError(f"fault = {fault!r}: expected a string")
    homed = o.get("homed")
    if not isinstance(homed, bool):
        raise ProtocolError(f"homed = {homed!r}: expected a boolean")
    cmd_seq = o.get("cmd_seq")
    if isinstance(cmd_seq, bool) or not isinstance(cmd_seq, int) or cmd_seq < -1:
        raise ProtocolError(f"cmd_seq = {cmd_seq!r}: expected an integer >= -1")
    owner = o.get("owner", "")
    if not isinstance(owner, str):
        raise ProtocolError(f"owner = {owner!r}: expected a string")
    return StageState(
        seq=_int(o, "seq"),
        stamp_ns=_int(o, "stamp_ns"),
        t_s=_num(o, "t_s", 0.0),
        counts=_pair(o, "counts", int),
        um_per_count=_num(o, "um_per_count", 0.0, lo_open=True),
        at_min=_pair(o, "at_min", bool),
        at_max=_pair(o, "at_max", bool),
        homed=homed,
        output_v=_pair(o, "output_v", float),
        cmd_seq=cmd_seq,
        pulses=_int(o, "pulses"),
        fault=fault,
        owner=owner,
        settled_ns=_int(o, "settled_ns") if "settled_ns" in o else 0,  # optional: older stages do not say
    )


# ----------------------------------------------------------------------------------- event
EVENT_KINDS = ("rejected", "expired", "stale", "cancelled", "deadman", "stopped", "limit", "homed", "fault",
               "started", "owner", "camera")
#: why a command was not executed (``reason`` of rejected / stale / expired / cancelled events)
DROP_REASONS = ("malformed", "not the owner", "queue full", "fault", "stale", "expired", "stopped", "lease released")


@dataclass(frozen=True)
class StageEvent:
    """stage -> all: something an operator or the daemon must know about."""

    seq: int
    stamp_ns: int
    kind: str
    message: str
    cmd_seq: int = -1
    held_s: float = 0.0  # for deadman: how long the output was held since the last refresh
    src: str = ""  # sender of the command concerned ("" if none)
    reason: str = ""  # machine-readable cause: one of DROP_REASONS for a command not executed


def encode_event(e: StageEvent) -> bytes:
    return _dump({"v": PROTOCOL_VERSION, "type": "event", **fields_of(e)})


def decode_event(payload: bytes | str) -> StageEvent:
    o = _obj(payload, "event")
    kind = o.get("kind")
    if kind not in EVENT_KINDS:
        raise ProtocolError(f"kind = {kind!r}: expected one of {', '.join(EVENT_KINDS)}")
    msg = o.get("message", "")
    if not isinstance(msg, str):
        raise ProtocolError(f"message = {msg!r}: expected a string")
    cmd_seq = o.get("cmd_seq", -1)
    if isinstance(cmd_seq, bool) or not isinstance(cmd_seq, int) or cmd_seq < -1:
        raise ProtocolError(f"cmd_seq = {cmd_seq!r}: expected an integer >= -1")
    src, reason = o.get("src", ""), o.get("reason", "")
    if not isinstance(src, str) or not isinstance(reason, str):
        raise ProtocolError(f"src = {src!r}, reason = {reason!r}: expected strings")
    return StageEvent(seq=_int(o, "seq"), stamp_ns=_int(o, "stamp_ns"), kind=kind, message=msg,
                      cmd_seq=cmd_seq, held_s=_num(o, "held_s", 0.0, default=0.0), src=src, reason=reason)


# ----------------------------------------------------------------------------------- lease
_OWNER_FORBIDDEN = set("/*$?#@ ")


def valid_owner(src: str) -> bool:
    """An owner's ``src`` names its liveliness token: one key chunk of 1-64 characters."""
    return isinstance(src, str) and 0 < len(src) <= 64 and not (_OWNER_FORBIDDEN & set(src))


def owner_text(owner: str, since_ns: int) -> str:
    """``<src> since <UTC time>`` for messages."""
    if not owner:
        return "nobody"
    t = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(since_ns / 1e9))
    return f"{owner} since {t}.{since_ns // 1_000_000 % 1000:03d}Z"


@dataclass(frozen=True)
class LeaseReply:
    """stage -> claimer: the answer to a claim (``granted``), and who holds the lease."""

    granted: bool
    owner: str
    since_ns: int
    message: str = ""


def encode_claim(src: str, key: str) -> bytes:
    """A claim of the stage's lease by ``src``, giving the stage the key its commands will be
    signed with (a query's payload reaches the stage's queryable only, never a subscriber)."""
    return _dump({"v": PROTOCOL_VERSION, "type": "claim", "src": src, "key": key, "stamp_ns": time.time_ns()})


def decode_claim(payload: bytes | str) -> tuple[str, str]:
    """(src, key) of a claim."""
    o = _obj(payload, "claim")
    src = o.get("src")
    if not isinstance(src, str) or not valid_owner(src):
        raise ProtocolError(f"src = {short(src, 80)}: expected 1-64 characters without / * $ ? # @ or spaces")
    key = o.get("key")
    if not (isinstance(key, str) and len(key) == LEASE_KEY_HEX and all(c in "0123456789abcdef" for c in key)):
        raise ProtocolError(f"key = {short(key)}: expected {LEASE_KEY_HEX} lower-case hex digits "
                            "(16 random bytes the claimer signs its commands with)")
    return src, key


def encode_lease(r: LeaseReply) -> bytes:
    return _dump({"v": PROTOCOL_VERSION, "type": "lease", **fields_of(r)})


def decode_lease(payload: bytes | str) -> LeaseReply:
    o = _obj(payload, "lease")
    if not isinstance(o.get("granted"), bool) or not isinstance(o.get("owner"), str):
        raise ProtocolError(f"lease {o!r}: expected granted (boolean) and owner (string)")
    return LeaseReply(granted=o["granted"], owner=o["owner"], since_ns=_int(o, "since_ns"),
                      message=str(o.get("message", "")))


# ----------------------------------------------------------------------------------- truth
@dataclass(frozen=True)
class SimTruth:
    """Simulator ground truth (benchmarks and tests only; nothing that controls reads it)."""

    source: str  # "state" or "frame"
    seq: int  # the state's or frame's seq it belongs to
    stamp_ns: int
    position_um: tuple[float, float]
    mark_center_px: tuple[float, float]


def encode_truth(t: SimTruth) -> bytes:
    d = fields_of(t)
    d["position_um"], d["mark_center_px"] = list(t.position_um), list(t.mark_center_px)
    return _dump({"v": PROTOCOL_VERSION, "type": "truth", **d})


def decode_truth(payload: bytes | str) -> SimTruth:
    o = _obj(payload, "truth")
    if o.get("source") not in ("state", "frame"):
        raise ProtocolError(f"source = {o.get('source')!r}: expected 'state' or 'frame'")
    return SimTruth(source=o["source"], seq=_int(o, "seq"), stamp_ns=_int(o, "stamp_ns"),
                    position_um=_pair(o, "position_um", float),
                    mark_center_px=_pair(o, "mark_center_px", float))


# ------------------------------------------------------------------------------------ info
def encode_info(info: dict[str, Any]) -> bytes:
    return _dump({"v": PROTOCOL_VERSION, "type": "info", **info})


def decode_info(payload: bytes | str) -> dict[str, Any]:
    o = _obj(payload, "info")
    for key in ("kind", "um_per_count", "axes", "camera"):
        if key not in o:
            raise ProtocolError(f"info is missing {key!r}")
    return o


# ----------------------------------------------------------------------------------- frame
FRAME_MAGIC = b"NAFR"
PIXEL_FORMATS = {0: ("mono8", np.uint8, 1), 1: ("mono16", np.uint16, 2)}
_FORMAT_CODES = {name: code for code, (name, _, _) in PIXEL_FORMATS.items()}
# magic, version u16, pixel format u16, seq u64, stamp_ns u64, width u32, height u32, stride u32, reserved u32
_FRAME_HEADER = struct.Struct("<4sHHQQIIII")
FRAME_HEADER_SIZE = _FRAME_HEADER.size  # 40 bytes


@dataclass(frozen=True)
class Frame:
    seq: int
    stamp_ns: int
    image: np.ndarray = field(repr=False)  # (height, width), uint8 (mono8) or uint16 (mono16)

    @property
    def pixel_format(self) -> str:
        return "mono16" if self.image.dtype == np.uint16 else "mono8"


def encode_frame(f: Frame) -> bytes:
    img = f.image
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise ProtocolError(f"image of shape {img.shape} and dtype {img.dtype}: expected 2-D uint8 or uint16")
    img = np.ascontiguousarray(img)
    h, w = img.shape
    header = _FRAME_HEADER.pack(FRAME_MAGIC, PROTOCOL_VERSION, _FORMAT_CODES[f.pixel_format],
                                f.seq, f.stamp_ns, w, h, w * img.itemsize, 0)
    return header + img.tobytes()


def decode_frame(payload: bytes | memoryview) -> Frame:
    buf = memoryview(payload)
    if len(buf) < FRAME_HEADER_SIZE:
        raise ProtocolError(f"frame of {len(buf)} bytes: shorter than its {FRAME_HEADER_SIZE}-byte header")
    magic, ver, fmt, seq, stamp_ns, w, h, stride, _ = _FRAME_HEADER.unpack_from(buf)
    if magic != FRAME_MAGIC:
        raise ProtocolError(f"frame magic {magic!r}: expected {FRAME_MAGIC!r}")
    if ver != PROTOCOL_VERSION:
        raise ProtocolError(f"frame version {ver}: expected {PROTOCOL_VERSION}")
    if fmt not in PIXEL_FORMATS:
        raise ProtocolError(f"frame pixel format {fmt}: expected one of {sorted(PIXEL_FORMATS)}")
    _, dtype, size = PIXEL_FORMATS[fmt]
    if w == 0 or h == 0 or stride < w * size:
        raise ProtocolError(f"frame shape {w}x{h} with stride {stride}: invalid")
    need = FRAME_HEADER_SIZE + stride * h
    if len(buf) != need:
        raise ProtocolError(f"frame of {len(buf)} bytes: expected {need} for {w}x{h}")
    rows = np.frombuffer(buf, dtype=np.uint8, count=stride * h, offset=FRAME_HEADER_SIZE).reshape(h, stride)
    image = rows[:, : w * size].copy().view(dtype).reshape(h, w)
    return Frame(seq=seq, stamp_ns=stamp_ns, image=image)


# ===================================================================== the daemon's operator API
# (docs/api.md) requests in, replies, status and events out; every message encodes to valid JSON
# by construction: a non-finite number becomes null (a failed measurement has no value).
REQUEST_OPS = ("align", "identify", "characterize", "home", "stop", "reset", "target")
API_OPS = ("status", *REQUEST_OPS)  # what a client may ask: the requests and the status query
START_OPS = ("home", "characterize", "identify", "align")  # the requests that start a procedure
_MAX_BODY_BYTES = 4096


def client_attachment(user: str | None = None, zid: str = "") -> bytes:
    """What a console says of itself with each request (the audit log's "who"):
    ``{"user": ..., "host": ..., "pid": ..., "zid": ...}``, by default the login name, this
    machine, this process and ``zid``, the id of the Zenoh session that sends. A claim, not a
    credential: Zenoh's access control decides."""
    import getpass
    import os
    import socket

    if user is None:
        try:
            user = getpass.getuser()
        except (KeyError, OSError):
            user = ""
    return json.dumps({"user": user[:64], "host": socket.gethostname()[:64], "pid": os.getpid(),
                       "zid": zid[:64]}).encode()


def short(value: Any, limit: int = 40) -> str:
    """``value`` as JSON text (``true``, ``null``, ``NaN``, ``"text"``), cut to ``limit``
    characters: error replies quote what the client sent in its own language, never at length."""
    try:
        text = json.dumps(value, allow_nan=True, ensure_ascii=False)
    except (TypeError, ValueError):  # not JSON, or an int too long to print
        try:
            text = repr(value)
        except ValueError:
            text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _finite_float(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


@dataclass(frozen=True)
class Request:
    """An accepted operator request: its verb, its id (the accepting reply gives it), its body."""

    op: str
    id: int
    target_px: tuple[float, float] | None = None
    repetitions: int | None = None  # characterize: recorded pulses per voltage and axis
    who: str = ""  # the sender as Zenoh knows it (session id), for the record
    reason: str = ""  # stop: why, in the operator's words (the result, the event, the audit log)
    ignored: str = ""  # stop: what of its body was ignored (a stop acts whatever its body)


def parse_request(op: str, payload: bytes, request_id: int, who: str = "") -> Request:
    """Validate an API request; ProtocolError names the bad field (quoting at most a short prefix
    of a bad value) and nothing changes."""
    if op not in REQUEST_OPS:
        raise ProtocolError(f"unknown request {short(op)}: expected one of {', '.join(REQUEST_OPS)}")
    if op == "stop":
        return parse_stop(payload, request_id, who)
    body: dict[str, Any] = {}
    if payload:
        if len(payload) > _MAX_BODY_BYTES:
            raise ProtocolError(f"request body of {len(payload)} bytes: at most {_MAX_BODY_BYTES}")
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            # ValueError: not JSON, or an integer of more digits than Python converts
            raise ProtocolError(f"request body is not JSON: {str(exc)[:80]}") from exc
        if not isinstance(body, dict):
            raise ProtocolError("request body: expected a JSON object")
    allowed = {"target_px"} if op in ("align", "target") else {"repetitions"} if op == "characterize" else set()
    extra = sorted(set(body) - allowed)
    if extra:
        raise ProtocolError(f"unknown field {short(extra[0])} for {short(op)}")
    target = None
    if "target_px" in body:
        t = body["target_px"]
        xy = [_finite_float(v) for v in t] if isinstance(t, list) and len(t) == 2 else [None]
        if any(v is None for v in xy):
            raise ProtocolError(f"target_px = {short(t)}: expected [x, y], two finite numbers (px)")
        target = (xy[0], xy[1])
    elif op == "target":
        raise ProtocolError("target: expected a body {\"target_px\": [x, y]}")
    reps = None
    if "repetitions" in body:
        reps = body["repetitions"]
        if isinstance(reps, bool) or not isinstance(reps, int) or not 2 <= reps <= 10000:
            raise ProtocolError(f"repetitions = {short(reps)}: expected an integer in [2, 10000]")
    return Request(op=op, id=request_id, target_px=target, repetitions=reps, who=who)  # type: ignore[arg-type]


def parse_stop(payload: bytes, request_id: int, who: str = "") -> Request:
    """A stop, whatever its body: it is safety, so it is never refused. An optional
    ``{"reason": "..."}`` (at most 200 characters) says why; anything else is ignored, and
    ``ignored`` says what."""
    reason, ignored = "", ""
    body: Any = None
    if payload.strip():
        try:
            body = json.loads(payload) if len(payload) <= _MAX_BODY_BYTES else ...
        except (UnicodeDecodeError, ValueError, RecursionError):
            body = ...
    if body is ...:
        ignored = f"a body of {len(payload)} bytes that is not a JSON object of at most {_MAX_BODY_BYTES} bytes"
    elif isinstance(body, dict):
        r = body.get("reason")
        if isinstance(r, str):
            reason = " ".join(r.split())[:200]
        elif "reason" in body:
            ignored = f"reason = {short(r)} (expected a string)"
        extra = sorted(set(body) - {"reason"})
        if extra:
            ignored = "; ".join(filter(None, (ignored, "unknown field" + "s" * (len(extra) > 1) + " "
                                               + ", ".join(short(k) for k in extra[:3]))))
    elif body is not None:
        ignored = f"a body {short(body)} (expected a JSON object)"
    return Request(op="stop", id=request_id, who=who, reason=reason, ignored=ignored)


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON types, with non-finite floats as null (tuples/arrays as lists)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable({f.name: getattr(value, f.name) for f in fields(value)})
    raise TypeError(f"not JSON-encodable: {type(value).__name__}")


def refusal(op: str, text: str) -> RequestRefused:
    """The error for a refusal that arrived on Zenoh's error-reply channel (``reply.err``):
    ``"<op> refused: <error>"``, with the daemon's JSON reply kept as ``reply``."""
    try:
        reply = json.loads(text)
    except (ValueError, RecursionError):
        reply = None
    if not isinstance(reply, dict) or not isinstance(reply.get("error"), str):
        reply = {"ok": False, "error": text[:300]}
    return RequestRefused(f"{op} refused: {reply['error']}", reply)


def encode_reply(ok: bool, **fields: Any) -> bytes:
    """An API reply: ``{"ok": true, "request": N, "op": ...}`` or ``{"ok": false, "error": ...}``."""
    return _dump(jsonable({"ok": ok, **fields}))


#: what every procedure's result holds, whether it succeeded or not (null where unknown): the
#: common keys, then the op's own; a result may add ``file``/``save_error`` (identify,
#: characterize) and, once the stage has moved without the daemon, ``valid``/``invalidated``
RESULT_KEYS = ("op", "request", "success", "reason", "pulses")
RESULT_OP_KEYS = {"home": ("counts",), "characterize": ("table",),
                  "identify": ("matrix", "residual_rms_px", "condition_number"),
                  "align": ("iterations", "residual_nm", "residual_px")}


def shape_result(result: dict[str, Any]) -> dict[str, Any]:
    """``result`` with every key of its op's shape (``RESULT_KEYS``, ``RESULT_OP_KEYS``):
    null where unknown, ``reason`` "" when there is none."""
    op = result.get("op")
    shaped: dict[str, Any] = {k: None for k in (*RESULT_KEYS, *RESULT_OP_KEYS.get(op, ()))}  # type: ignore[arg-type]
    shaped["reason"] = ""
    shaped.update(result)
    return shaped


#: every counter of the status, present (0) from the first status on
STATUS_COUNTERS = ("vision_errors", "decide_errors", "record_errors", "requests_refused")


@dataclass(frozen=True)
class Status:
    """daemon -> all (``daemon/status``, and the reply of ``api/status``); see docs/api.md."""

    software: str
    station: str
    mode: str
    fault: str
    tick: int
    stage_alive: bool
    counts: tuple[int, int] | None
    homed: bool
    target_px: tuple[float, float] | None
    matrix: tuple[tuple[float, float], tuple[float, float]] | None
    step_models: str
    mark: dict[str, Any] | None  # {"found", "reason", "center_px"}
    last_result: dict[str, Any]
    lateness_ms: dict[str, float] | None  # {"p50", "p99"}
    overruns: int
    counters: dict[str, int] = field(default_factory=dict)  # vision errors, refused frames, ...
    #: per phase (read, sense, decide, act, record): {"p50", "p99", "max", "max_ever", "budget",
    #: "over"} in ms over the last ~1 min of ticks, and "gc": the collector's work in the slack
    phases_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    #: while a procedure runs: {"pulses": n, "phase": "...", "error_nm": [x, y] | null}
    progress: dict[str, Any] | None = None


_STATUS_FIELDS = tuple(Status.__dataclass_fields__)


def _plain_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in fields(value)}
    raise TypeError(f"not JSON-encodable: {type(value).__name__}")


def encode_status(s: Status) -> bytes:
    """The status as JSON, at every tick: its fields straight to the C encoder (asdict's deep
    copy and a Python walk cost ~5x the encoding itself); only a status holding a non-finite
    number (which becomes null) takes the walk through ``jsonable``."""
    doc = {"v": PROTOCOL_VERSION, "type": "status", **{k: getattr(s, k) for k in _STATUS_FIELDS}}
    try:
        return json.dumps(doc, separators=(",", ":"), allow_nan=False, default=_plain_default).encode()
    except ValueError:  # NaN or infinity somewhere: null, as in every message
        return _dump(jsonable(doc))


def decode_status(payload: bytes | str) -> Status:
    o = _obj(payload, "status")
    names = {f for f in Status.__dataclass_fields__}
    missing = sorted(names - set(o) - {"counters", "phases_ms", "progress"})
    if missing:
        raise ProtocolError(f"status is missing {missing[0]!r}")
    vals = {k: o[k] for k in names if k in o}
    for k in ("counts", "target_px"):
        if vals[k] is not None:
            vals[k] = tuple(vals[k])
    if vals["matrix"] is not None:
        vals["matrix"] = tuple(tuple(r) for r in vals["matrix"])
    return Status(**vals)


EVENT_LEVELS = ("info", "warn", "error")


@dataclass(frozen=True)
class Event:
    """daemon -> all (``daemon/event``): mode changes and results (info), refusals and dropped
    pulses (warn), faults (error)."""

    level: str
    message: str
    mode: str
    tick: int
    stamp_ns: int

    def __post_init__(self) -> None:
        if self.level not in EVENT_LEVELS:
            raise ProtocolError(f"level = {self.level!r}: expected one of {', '.join(EVENT_LEVELS)}")

    def __str__(self) -> str:
        return f"{self.level}: {self.message}"


def encode_daemon_event(e: Event) -> bytes:
    return _dump({"v": PROTOCOL_VERSION, "type": "event", **jsonable(asdict(e))})


def decode_daemon_event(payload: bytes | str) -> Event:
    o = _obj(payload, "event")
    msg = o.get("message")
    if not isinstance(msg, str) or not isinstance(o.get("mode"), str):
        raise ProtocolError("event: expected string message and mode")
    return Event(level=o.get("level"), message=msg, mode=o["mode"], tick=_int(o, "tick"),
                 stamp_ns=_int(o, "stamp_ns"))
