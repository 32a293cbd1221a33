"""The stage protocol's rules, pure: commands, claims and tokens in, outputs and events out, time stepped by hand."""

from __future__ import annotations

import json

import pytest

from daemon.errors import ConfigError
from daemon.io import messages as m
from daemon.stage.config import load_station_config
from daemon.stage.drivers import camera_factory, motion_factory
from daemon.stage.rules import StageRules

Q = 0.01
OWNER = "daemon-1-aa"
KEY = "0123456789abcdef" * 2  # the owner's lease key, given in its claim


def cmd(seq: int, op: str = "pulse", src: str = OWNER, key: str | None = KEY, **kw) -> bytes:
    """A command, signed with ``key`` (None: unsigned)."""
    c = m.StageCommand(seq=seq, op=op, src=src, **kw)
    return m.encode_command(m.sign_command(key, c) if key else c)


def owned() -> StageRules:
    r = StageRules(quantum_s=Q)
    r.token_put(OWNER, 0.0)
    assert r.lease.owner == ""  # a token alone takes no lease: a restarted stage knows no key
    assert r.claim(OWNER, 0.0, KEY).granted and r.lease.owner == OWNER
    r.drain_events()
    return r


def kinds(r: StageRules) -> list[tuple[str, str]]:
    return [(e.kind, e.reason) for e in r.drain_events()]


def test_malformed_is_rejected_and_changes_nothing() -> None:
    r = owned()
    r.command(b'{"v":3,"type":"cmd","seq":1,"op":"pulse","vx":NaN}', 0.0)
    r.command(json.dumps({"v": 1, "type": "cmd", "seq": 2, "op": "pulse"}).encode(), 0.0)
    assert kinds(r) == [("rejected", "malformed")] * 2
    assert r.tick(0.0).output is None and r.last_seq == -1


def test_only_the_owner_moves_and_anyone_stops() -> None:
    r = owned()
    r.command(cmd(1, "jog", src="intruder", vx=0.5, ttl_s=1.0), 0.0)
    ev = r.drain_events()[0]
    assert (ev.kind, ev.reason, ev.src) == ("rejected", "not the owner", "intruder") and OWNER in ev.message
    r.command(cmd(1, "jog", vx=0.5, ttl_s=1.0), 0.0)
    assert r.tick(0.0).output == (0.5, 0.0)
    r.command(cmd(1, "stop", src="intruder"), 0.005)
    assert r.tick(0.01).output is None and kinds(r) == [("stopped", "stopped")]
    assert r.cmd_seq == 1  # a stranger's stop does not move the owner's confirmation


def test_claims_refuse_a_second_owner_by_name() -> None:
    r = StageRules(quantum_s=Q)
    r.wall_ns = lambda: 1_765_000_000_000_000_000
    assert r.claim("a-1", 0.0, KEY).granted
    refused = r.claim("b-2", 0.1, KEY)
    assert not refused.granted and refused.owner == "a-1" and "a-1 since 2025-12-06T" in refused.message
    assert r.claim("a-1", 0.2, KEY).granted  # the owner may ask again
    assert not r.claim("a-1", 0.2, "f" * 32).granted  # in the owner's name with another key: a forger
    assert r.lease.key == KEY
    assert not r.claim("bad/src", 0.3, KEY).granted


def test_a_forger_using_the_owners_name_is_refused_and_changes_nothing() -> None:
    """The owner's src is public (every state names it); its key is not: a command in the owner's
    name without the owner's signature is refused and leaves the seq alone, so no forged seq of
    10^15 can lock the owner out."""
    r = owned()
    for key in (None, "e" * 32):
        r.command(cmd(10**15, "jog", key=key, vx=0.9, ttl_s=5.0), 0.0)
        ev = r.drain_events()[0]
        assert (ev.kind, ev.reason) == ("rejected", "not the owner") and "not signed" in ev.message
    r.command(cmd(10**15, "stop", key=None), 0.0)  # a stop is obeyed from anyone ...
    assert r.last_seq == -1 and r.cmd_seq == -1  # ... but moves no seq unless it is the owner's
    r.drain_events()
    r.command(cmd(1, vx=0.3), 0.01)
    assert r.tick(0.02).output == (0.3, 0.0) and r.drain_events() == []


def test_stale_seq_and_queue_limit() -> None:
    r = owned()
    r.command(cmd(5), 0.0)
    r.command(cmd(5), 0.0)
    r.command(cmd(3), 0.0)
    assert kinds(r) == [("stale", "stale")] * 2
    for s in range(6, 6 + r.max_pending):
        r.command(cmd(s, ttl_s=5.0), 0.0)
    assert kinds(r) == [("rejected", "queue full")]


def test_pulse_quanta_expiry_and_stop_cancels_the_queue() -> None:
    r = owned()
    r.command(cmd(1, vx=0.3, on_s=0.03), 0.0)
    r.command(cmd(2, vx=0.3, ttl_s=0.02), 0.0)
    outs = [r.tick(0.01 * i).output for i in range(1, 5)]
    assert outs == [(0.3, 0.0)] * 3 + [None]  # three quanta, then the second pulse is too old
    assert kinds(r) == [("expired", "expired")]
    r.command(cmd(3, vx=0.3, on_s=0.05), 0.1)
    r.command(cmd(4, vx=0.3, ttl_s=5.0), 0.1)
    assert r.tick(0.11).output == (0.3, 0.0)
    r.command(cmd(5, "stop"), 0.115)
    assert r.tick(0.12).output is None and r.cmd_seq == 5
    assert kinds(r) == [("cancelled", "stopped"), ("stopped", "stopped")]


def test_jog_deadman_measures_how_long_it_held() -> None:
    r = owned()
    r.command(cmd(1, "jog", vx=-0.4, ttl_s=0.1), 0.0)
    assert all(r.tick(0.01 * i).output == (-0.4, 0.0) for i in range(1, 11))
    assert r.tick(0.11).output is None
    ev = r.drain_events()[0]
    assert ev.kind == "deadman" and ev.held_s == pytest.approx(0.11)


def test_owner_token_gone_releases_the_lease_at_once_and_frees_the_stage() -> None:
    r = owned()
    r.command(cmd(1, "jog", vx=0.5, ttl_s=5.0), 0.0)
    assert r.tick(0.01).output == (0.5, 0.0)
    r.token_gone(OWNER, 0.015)
    assert r.output_v == (0.0, 0.0) and r.tick(0.02).output is None and r.lease.owner == ""
    assert ("owner", "released") in kinds(r)
    assert r.claim("new-2", 0.03, KEY).granted and r.last_seq == -1  # the next owner starts its seq afresh


def test_a_claim_without_its_token_is_released_after_the_grace() -> None:
    r = StageRules(quantum_s=Q, claim_grace_s=1.0)
    assert r.claim("ghost-1", 0.0, KEY).granted
    r.tick(0.5)
    assert r.lease.owner == "ghost-1"
    r.tick(1.5)
    assert r.lease.owner == ""


def test_fault_holds_zero_volts_and_refuses_motion() -> None:
    r = owned()
    r.set_fault("amplifier over-temperature")
    r.command(cmd(1, vx=0.3), 0.0)
    assert r.tick(0.01).output is None
    assert kinds(r) == [("fault", "fault"), ("rejected", "fault")]


def test_station_config_names_drivers_and_refuses_unknown_ones(tmp_path) -> None:
    c = load_station_config("configs/stage-opencv.toml")
    assert (c.motion.driver, c.camera.driver, c.camera.options["source"]) == ("sim", "opencv", "mark.avi")
    assert "driver" not in c.sim["camera"] and "motion" not in c.sim
    with pytest.raises(ConfigError, match="motion.driver = 'stepper'"):
        motion_factory("stepper")
    with pytest.raises(ConfigError, match="camera.driver"):
        camera_factory("nosuch.module:make")


def test_the_analog_skeleton_refuses_to_start() -> None:
    from daemon.stage.analog_motion import AnalogMotion
    from daemon.stage.drivers import DriverError

    with pytest.raises(DriverError, match="skeleton that has never run on hardware"):
        AnalogMotion({}).open()
