"""The daemon's API messages: requests validated with a short quote of what is wrong, status and
events that round-trip and are valid JSON whatever the state holds (NaN included)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.errors import ProtocolError
from daemon.io import messages as m

anything = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=10)


@settings(max_examples=100)
@given(st.sampled_from(m.REQUEST_OPS), anything)
def test_any_body_gives_a_request_or_a_protocol_error(op, body) -> None:
    payload = json.dumps(body, allow_nan=True).encode()
    try:
        r = m.parse_request(op, payload, 1)
    except ProtocolError as exc:
        assert len(str(exc)) < 200  # never echoes a large input back
        return
    assert r.op == op and r.id == 1
    assert r.target_px is None or all(math.isfinite(v) for v in r.target_px)


@pytest.mark.parametrize("payload", [
    b"[" * 5000 + b"]" * 5000,  # nesting deeper than the parser's recursion limit
    b'{"target_px": [' + b"9" * 5000 + b", 1]}",  # an integer of thousands of digits
    b'{"target_px": [' + b"9" * 400 + b", 1]}",  # a number no float holds
    b'{"target_px": "' + b"x" * 3000 + b'"}',
    b"\xff\xfe",
])
def test_hostile_bodies_are_refused_with_a_short_reason(payload) -> None:
    with pytest.raises(ProtocolError) as exc:
        m.parse_request("align", payload, 1)
    assert len(str(exc.value)) < 200


finite = st.floats(-1e6, 1e6, allow_nan=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=100)
@given(st.sampled_from(["idle", "aligning", "fault"]), st.integers(0, 2**40), any_float, any_float,
       st.none() | st.tuples(st.integers(-2**31, 2**31), st.integers(-2**31, 2**31)), st.booleans())
def test_status_is_valid_json_in_any_state_and_round_trips(mode, tick, rx, ry, counts, found) -> None:
    s = m.Status(software="nanoalign t", station="s1", mode=mode, fault="", tick=tick, stage_alive=True,
                 counts=counts, homed=False, target_px=(rx, ry) if math.isfinite(rx) and math.isfinite(ry) else None,
                 matrix=((3.5, 0.0), (0.1, 3.6)), step_models="Table 1 (paper)",
                 mark={"found": found, "reason": "", "center_px": [rx, ry]},
                 last_result={"op": "align", "success": False, "residual_nm": [rx, ry], "request": 3},
                 lateness_ms={"p50": 0.1, "p99": 1.0}, overruns=0, counters={"vision_errors": 2})
    payload = m.encode_status(s)
    json.loads(payload, parse_constant=lambda c: pytest.fail(f"{c} in status"))
    back = m.decode_status(payload)
    assert (back.mode, back.tick, back.counts, back.counters) == (mode, tick, counts, {"vision_errors": 2})
    nm = back.last_result["residual_nm"]
    assert nm == [v if math.isfinite(v) else None for v in (rx, ry)]


def test_event_round_trip_and_levels() -> None:
    e = m.Event(level="error", message="fault: stage gone", mode="fault", tick=12, stamp_ns=5)
    assert m.decode_daemon_event(m.encode_daemon_event(e)) == e
    assert str(e) == "error: fault: stage gone"
    with pytest.raises(ProtocolError, match="level"):
        m.Event(level="loud", message="", mode="idle", tick=0, stamp_ns=0)


def test_replies_are_valid_json() -> None:
    assert json.loads(m.encode_reply(True, request=4, op="align")) == {"ok": True, "request": 4, "op": "align"}
    assert json.loads(m.encode_reply(False, error="x", value=float("nan"))) == {"ok": False, "error": "x",
                                                                                 "value": None}
