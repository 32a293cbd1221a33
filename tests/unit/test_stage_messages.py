"""Protocol 2's new wire parts: the lease's claim and reply, the state's owner, the event's src and reason."""

from __future__ import annotations

import pytest

from daemon.errors import ProtocolError
from daemon.io import messages as m
from daemon.io.keys import StationKeys
from daemon.io.stage_client import fresh_src


def test_claim_lease_state_and_event_round_trip() -> None:
    key = "ab" * 16
    assert m.decode_claim(m.encode_claim("d-1-ab", key)) == ("d-1-ab", key)
    r = m.LeaseReply(granted=False, owner="d-1-ab", since_ns=1_765_000_000_123_000_000, message="owned by …")
    assert m.decode_lease(m.encode_lease(r)) == r
    s = m.StageState(seq=1, stamp_ns=2, t_s=0.1, counts=(1, 2), um_per_count=0.02, at_min=(False, False),
                     at_max=(False, False), homed=False, output_v=(0.0, 0.0), cmd_seq=-1, pulses=0, owner="d-1-ab")
    assert m.decode_state(m.encode_state(s)).owner == "d-1-ab"
    e = m.StageEvent(seq=1, stamp_ns=5, kind="rejected", message="not the owner: …", cmd_seq=4, src="x",
                     reason="not the owner")
    assert m.decode_event(m.encode_event(e)) == e


@pytest.mark.parametrize("src", ["", "a/b", "a b", "x*", "n" * 65])
def test_a_claim_needs_a_src_that_names_a_token(src: str) -> None:
    with pytest.raises(ProtocolError, match="src ="):
        m.decode_claim(m.encode_claim(src, "ab" * 16))


@pytest.mark.parametrize("key", ["", "ab", "AB" * 16, "g" * 32, 5])
def test_a_claim_needs_a_key_of_sixteen_random_bytes(key) -> None:
    with pytest.raises(ProtocolError, match="key ="):
        m.decode_claim(m.encode_claim("d-1", key))


def test_a_signature_covers_every_field_and_survives_the_wire() -> None:
    key = "5a" * 16
    c = m.sign_command(key, m.StageCommand(seq=7, op="pulse", vx=0.3, vy=-0.1 / 3, on_s=0.01, src="d-1"))
    back = m.decode_command(m.encode_command(c))
    assert back == c and m.mac_valid(key, back) and not m.mac_valid("5b" * 16, back)
    for change in ({"seq": 8}, {"vx": 0.31}, {"src": "d-2"}, {"op": "jog"}):
        assert not m.mac_valid(key, m.StageCommand(**{**c.__dict__, **change}))
    assert not m.mac_valid("", c)


def test_fresh_src_is_unique_per_client_and_a_valid_key_chunk() -> None:
    a, b = fresh_src("nanoalign-daemon-sim1"), fresh_src("nanoalign-daemon-sim1")
    assert a != b and a.startswith(f"nanoalign-daemon-sim1-{__import__('os').getpid()}-")
    long = fresh_src("x y/z" * 30)
    assert m.valid_owner(long) and len(long) <= 64
    assert StationKeys("sim1").stage_owner(a) == f"nanoalign/sim1/stage/owner/{a}"
    assert m.owner_text("d-1", 1_765_000_000_123_000_000) == "d-1 since 2025-12-06T05:46:40.123Z"


def test_the_state_says_when_the_output_came_back_to_0_v_and_older_stages_need_not() -> None:
    s = m.StageState(seq=1, stamp_ns=20, t_s=0.1, counts=(1, 2), um_per_count=0.02, at_min=(False, False),
                     at_max=(False, False), homed=False, output_v=(0.0, 0.0), cmd_seq=3, pulses=1, settled_ns=15)
    assert m.decode_state(m.encode_state(s)) == s
    old = m.encode_state(s).replace(b',"settled_ns":15', b"")
    assert b"settled_ns" not in old and m.decode_state(old).settled_ns == 0
    with pytest.raises(ProtocolError, match="settled_ns"):
        m.decode_state(m.encode_state(s).replace(b'"settled_ns":15', b'"settled_ns":-1'))
