"""The daemon's loop keeps the stage safe and itself alive: every phase contains its failures, a
stop acts at once, and every accepted request ends in a result (in lock-step, no network)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.errors import ConfigError, NanoalignError
from daemon.io import messages as msg
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.daemon_config import load_daemon_config
from daemon.loop import open_daemon
from daemon.sim.link import LockstepLink, run_lockstep
from daemon.sim.stage import load_sim_config

A = np.asarray(paper.TABLE4_CASE_I)


class Ticks:
    def __init__(self, fail: bool = False) -> None:
        self.ticks, self.fail = [], fail

    def log_static(self, record) -> None:
        pass

    def wants_image(self) -> bool:
        return False

    def log_tick(self, record) -> None:
        if self.fail:
            raise OSError("disk full")
        self.ticks.append(record)

    def close(self, timeout_s: float = 5.0) -> None:
        pass


class BrokenLink(LockstepLink):
    """A link whose pulses cannot be sent (the session went away under it)."""

    def pulse(self, vx, vy, on_s=paper.PULSE_ON_S, ttl_s=0.1):
        raise ConnectionError("session closed")


def _daemon(tmp_path, seed=1, link_cls=LockstepLink, recorder=None, matrix=True, sim=None):
    if matrix:
        moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
        save_characteristic_matrix(tmp_path / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    link = link_cls(load_sim_config(sim or {}), seed=seed)
    cfg, _ = load_daemon_config(None, {"calibration": {"matrix_file": str(tmp_path / "m.json"),
                                                       "characterization_file": ""}})
    rec = recorder or Ticks()
    d = open_daemon(cfg, None, stage=link, recorder=rec, clock=link.clock.now, wall_ns=link.clock.wall_ns)
    run_lockstep(d, link, 3)
    return d, link, rec


def _events(rec) -> list[str]:
    return [e for r in rec.ticks for e in r.events]


def test_a_mono16_frame_neither_kills_the_daemon_nor_moves_the_stage(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    image = (link.frame.image.astype(np.uint16) << 8)  # a protocol-legal 16-bit frame
    link.frame = msg.Frame(seq=link.frame.seq + 1, stamp_ns=link.clock.wall_ns(), image=image)
    d.tick()
    st = d.status()
    assert st.mode == "idle" and st.mark is not None
    assert st.mark["found"] or st.mark["reason"]  # a result or a reason, never an exception


def test_a_vision_exception_is_a_frame_without_a_mark(tmp_path, monkeypatch) -> None:
    import daemon.loop

    def explode(*_a, **_k):
        raise FloatingPointError("a bug in vision")

    d, link, rec = _daemon(tmp_path)
    monkeypatch.setattr(daemon.loop, "find_fiducial", explode)  # fault injection
    monkeypatch.setattr(d.sensing.tracker, "find", explode)  # the ROI tracker too (on by default)
    run_lockstep(d, link, 10)  # idle vision runs at 5 Hz: one vision frame in 7 ticks
    st = d.status()
    assert st.mode == "idle" and st.counters["vision_errors"] >= 1
    assert st.mark == {"found": False, "reason": "vision error: FloatingPointError: a bug in vision",
                       "center_px": None, "radius_px": None}


def test_a_failure_to_command_the_stage_is_a_fault_at_0_v(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path, link_cls=BrokenLink)
    req = d.submit("align", b'{"target_px": [400.0, 250.0]}')
    run_lockstep(d, link, 30, until=lambda d: d.mode == "fault")
    assert d.mode == "fault" and d.fault_reason.startswith("could not command the stage: ConnectionError")
    assert link.events[-1].kind == "stopped"
    assert d.last_result["request"] == req.id and not d.last_result["success"]


def test_a_recorder_that_fails_is_counted_and_the_loop_goes_on(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path, recorder=Ticks(fail=True))
    run_lockstep(d, link, 5)
    assert d.mode == "idle" and d.status().counters["record_errors"] >= 5


def test_stop_wins_over_a_storm_of_requests_in_the_same_tick(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    align = d.submit("align", b'{"target_px": [420.0, 260.0]}')
    run_lockstep(d, link, 5)
    assert d.mode == "aligning"
    d.submit("stop")
    assert link.events[-1].kind == "stopped"  # 0 V at once, before any tick
    refused = 0
    for _ in range(200):
        try:
            d.submit("reset")
        except NanoalignError as exc:
            refused += 1
            assert "queue full" in str(exc)
    assert refused > 0  # the new requests are refused, the stop is never dropped
    run_lockstep(d, link, 1)
    assert d.mode == "idle"
    assert d.last_result == {"op": "align", "success": False, "reason": "stopped by the operator",
                             "request": align.id, "pulses": d.last_result["pulses"], "iterations": None,
                             "residual_nm": None, "residual_px": None}


def test_a_second_start_in_the_same_tick_is_refused_at_once(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    d.submit("home")
    with pytest.raises(NanoalignError, match="starts at the next tick"):
        d.submit("identify")


def test_targets_the_mark_cannot_reach_and_starts_without_a_stage_are_refused(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    r = d.mark.radius_px
    with pytest.raises(NanoalignError, match="would leave"):
        d.submit("align", json.dumps({"target_px": [r / 2, 240.0]}).encode())
    link.alive = False
    run_lockstep(d, link, 1)
    with pytest.raises(NanoalignError, match="not up"):
        d.submit("home")


def test_a_target_cannot_change_during_an_alignment(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    d.submit("align", b'{"target_px": [420.0, 260.0]}')
    run_lockstep(d, link, 3)
    with pytest.raises(NanoalignError, match="during an alignment"):
        d.submit("target", b'{"target_px": [400.0, 250.0]}')


def test_every_accepted_request_ends_in_a_result(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    home = d.submit("home")
    link.alive = False  # the stage goes before the tick takes the request
    run_lockstep(d, link, 30, until=lambda d: d.mode == "fault")
    assert d.last_result["request"] == home.id and not d.last_result["success"]
    assert "stage gone" in d.last_result["reason"]


def test_motion_nobody_here_commanded_is_a_fault_at_0_v_and_invalidates_the_last_result(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    d.submit("align", b'{"target_px": [400.0, 250.0]}')
    run_lockstep(d, link, 400, until=lambda d: d.mode != "aligning")
    assert d.mode == "idle" and d.last_result["success"]
    goals = [r.goal_um for r in rec.ticks if r.goal_um is not None]  # the viewer's camera position
    assert goals and all(len(g) == 2 for g in goals)
    x, y = link.stage.truth().position_um
    link.stage.set_true_position(x + 0.5, y)  # someone moves the stage: 25 counts
    run_lockstep(d, link, 3)
    assert d.mode == "fault" and "without a command from this daemon" in d.fault_reason
    assert link.events[-1].kind == "stopped"  # 0 V commanded: a stranger's jog ends too
    assert d.last_result["valid"] is False and "without a command from this daemon" in d.last_result["invalidated"]
    assert any("moved (+25, +0) counts without a command" in e for e in _events(rec))


def test_motion_nobody_here_commanded_during_an_alignment_is_a_fault(tmp_path) -> None:
    d, link, rec = _daemon(tmp_path)
    d.submit("align", b'{"target_px": [430.0, 260.0]}')
    # a tick of the alignment that sent nothing (waiting for a frame of its last, confirmed pulse)
    run_lockstep(d, link, 200, until=lambda d: d.mode == "aligning" and d.stage.state.cmd_seq > 2
                 and rec.ticks[-1].command is None and rec.ticks[-2].command is None)
    x, y = link.stage.truth().position_um
    link.stage.set_true_position(x, y - 1.0)
    run_lockstep(d, link, 30, until=lambda d: d.mode == "fault")
    assert d.mode == "fault" and "without a command from this daemon" in d.fault_reason


def test_a_travel_limit_faults_and_an_alignment_away_from_it_recovers(tmp_path) -> None:
    """At a limit switch the stage may only be driven off it: reset, then align away, succeeds."""
    d, link, _ = _daemon(tmp_path, seed=3, sim={"stage": {"x": {"travel_um": [-0.6, 30.0]}}})
    cx, cy = d.mark.center_px
    px_per_um = A @ np.array([1.0, 0.0])  # the mark's image motion per µm of x
    toward = (cx - 2.0 * px_per_um[0], cy - 2.0 * px_per_um[1])  # 2 µm of -x: past the -0.6 µm end
    d.submit("align", json.dumps({"target_px": list(toward)}).encode())
    run_lockstep(d, link, 400, until=lambda d: d.mode == "fault")
    assert "travel limit reached" in d.fault_reason and link.state.at_min[0]
    d.submit("reset")
    run_lockstep(d, link, 3)
    assert d.mode == "idle"
    away = (cx + 0.5 * px_per_um[0], cy + 0.5 * px_per_um[1])  # 0.5 µm of +x from the start: off the limit
    d.submit("align", json.dumps({"target_px": list(away)}).encode())
    run_lockstep(d, link, 600, until=lambda d: d.mode != "aligning" and d.last_result.get("op") == "align")
    assert d.mode == "idle" and d.last_result["success"], (d.fault_reason, d.last_result)
    assert not link.state.at_min[0]



def test_the_belief_controller_is_a_daemon_setting_and_refuses_online_gain_adaptation() -> None:
    """``align.controller = "belief"`` (the ±5 nm setting of docs/benchmarks.md; its policy takes
    seconds to solve, so the daemon run itself is bench/daemon_5nm.py)."""
    cfg, _ = load_daemon_config(None, {"align": {"controller": "belief", "adapt_gain": False}})
    assert cfg.align.controller == "belief"
    with pytest.raises(ConfigError, match="adapt_gain = true with align.controller = 'belief'"):
        load_daemon_config(None, {"align": {"controller": "belief", "adapt_gain": True}})
