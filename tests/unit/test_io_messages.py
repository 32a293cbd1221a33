"""Wire messages: round trips, and malformed messages rejected with the field named."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.errors import ProtocolError
from daemon.io import messages as m
from daemon.io.keys import PROTOCOL_VERSION, StationKeys, all_stations_alive
from daemon.errors import ConfigError

finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=50)
@given(st.integers(0, 2**53), st.sampled_from(m.COMMAND_OPS), finite, finite,
       st.floats(0.001, 1.0), st.floats(0.001, 10.0), st.text(max_size=64))
def test_command_round_trip(seq, op, vx, vy, on_s, ttl_s, src) -> None:
    c = m.StageCommand(seq=seq, op=op, vx=vx, vy=vy, on_s=on_s, ttl_s=ttl_s, stamp_ns=123, src=src)
    assert m.decode_command(m.encode_command(c)) == c


def _cmd(**kw) -> bytes:
    d = {"v": PROTOCOL_VERSION, "type": "cmd", "seq": 1, "op": "pulse", "vx": 0.3, "vy": 0.0, "on_s": 0.01, "ttl_s": 0.1}
    d.update(kw)
    return json.dumps({k: v for k, v in d.items() if v is not ...}).encode()


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        (b"not json", "JSON"),
        (b"[1, 2]", "object"),
        (_cmd(v=PROTOCOL_VERSION + 1), "v ="),
        (_cmd(type="state"), "type ="),
        (_cmd(op="fly"), "op ="),
        (_cmd(seq=-1), "seq ="),
        (_cmd(seq=1.5), "seq ="),
        (_cmd(seq=...), "seq ="),
        (_cmd(vx=1.2), "vx ="),
        (_cmd(vy="0.3"), "vy ="),
        (_cmd(vx=float("nan")), "vx ="),
        (_cmd(vy=float("inf")), "vy ="),
        (_cmd(on_s=0), "on_s ="),
        (_cmd(on_s=20.0), "on_s ="),
        (_cmd(ttl_s=-1), "ttl_s ="),
        (_cmd(extra=1), "unknown field"),
        (_cmd(src=5), "src ="),
    ],
)
def test_malformed_command_rejected(payload: bytes, field: str) -> None:
    with pytest.raises(ProtocolError, match=field):
        m.decode_command(payload)


def test_command_cannot_be_built_invalid() -> None:
    with pytest.raises(ProtocolError, match="vx"):
        m.StageCommand(seq=1, op="pulse", vx=float("nan"))
    with pytest.raises(ProtocolError, match="op"):
        m.StageCommand(seq=1, op="teleport")


def test_state_event_truth_info_round_trip() -> None:
    s = m.StageState(seq=3, stamp_ns=10, t_s=1.5, counts=(-12, 40), um_per_count=0.02, at_min=(False, True),
                     at_max=(False, False), homed=True, output_v=(0.3, -0.35), cmd_seq=-1, pulses=7, fault="")
    assert m.decode_state(m.encode_state(s)) == s
    assert s.position_um == pytest.approx((-0.24, 0.8))
    e = m.StageEvent(seq=1, stamp_ns=5, kind="deadman", message="0 V", cmd_seq=4, held_s=0.11)
    assert m.decode_event(m.encode_event(e)) == e
    t = m.SimTruth(source="frame", seq=2, stamp_ns=9, position_um=(0.1, -0.2), mark_center_px=(383.5, 246.5))
    assert m.decode_truth(m.encode_truth(t)) == t
    info = {"kind": "simulated", "um_per_count": 0.02, "axes": ["x", "y"], "camera": {"width": 768}}
    assert m.decode_info(m.encode_info(info))["camera"] == {"width": 768}


@pytest.mark.parametrize("bad", [{"counts": [1]}, {"counts": [1, 2.5]}, {"homed": 1}, {"at_min": [0, 1]},
                                 {"output_v": [0.1, None]}, {"cmd_seq": -2}, {"fault": 3}])
def test_malformed_state_rejected(bad: dict) -> None:
    s = m.StageState(seq=3, stamp_ns=10, t_s=1.5, counts=(1, 2), um_per_count=0.02, at_min=(False, False),
                     at_max=(False, False), homed=True, output_v=(0.0, 0.0), cmd_seq=1, pulses=7)
    d = json.loads(m.encode_state(s))
    d.update(bad)
    with pytest.raises(ProtocolError, match=next(iter(bad))):
        m.decode_state(json.dumps(d))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_frame_round_trip(dtype) -> None:
    img = (np.arange(494 * 768) % 251).astype(dtype).reshape(494, 768)
    f = m.Frame(seq=42, stamp_ns=1_700_000_000_000_000_000, image=img)
    raw = m.encode_frame(f)
    assert len(raw) == m.FRAME_HEADER_SIZE + img.nbytes
    g = m.decode_frame(raw)
    assert g.seq == 42 and g.stamp_ns == f.stamp_ns and g.image.dtype == dtype
    assert np.array_equal(g.image, img) and g.image.flags.writeable


def test_malformed_frames_rejected() -> None:
    raw = m.encode_frame(m.Frame(seq=1, stamp_ns=2, image=np.zeros((10, 20), np.uint8)))
    with pytest.raises(ProtocolError, match="shorter"):
        m.decode_frame(raw[:10])
    with pytest.raises(ProtocolError, match="expected 240"):
        m.decode_frame(raw[:-1])
    with pytest.raises(ProtocolError, match="magic"):
        m.decode_frame(b"XXXX" + raw[4:])
    with pytest.raises(ProtocolError, match="version"):
        m.decode_frame(raw[:4] + b"\x07\x00" + raw[6:])
    with pytest.raises(ProtocolError, match="pixel format"):
        m.decode_frame(raw[:6] + b"\x09\x00" + raw[8:])
    with pytest.raises(ProtocolError, match="expected 2-D"):
        m.encode_frame(m.Frame(seq=1, stamp_ns=2, image=np.zeros((2, 3, 3), np.uint8)))


def test_keys_live_under_one_prefix_per_station() -> None:
    k = StationKeys("line3-a")
    assert k.stage_cmd == "nanoalign/line3-a/stage/cmd"
    assert k.camera_frame == "nanoalign/line3-a/camera/frame"
    assert k.sim_truth == "nanoalign/line3-a/sim/truth"
    assert all_stations_alive() == "nanoalign/*/stage/alive"
    for bad in ("", "a/b", "a*", "x y"):
        with pytest.raises(ConfigError, match="station"):
            StationKeys(bad)
