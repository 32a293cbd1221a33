"""The daemon's own loop on the in-process simulated stage, stepped on a simulated clock.

Deterministic: the same seed gives the same ticks bit for bit. No network: the stage link is the
in-process one and the operator endpoint the in-memory one.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from daemon import paper
from daemon.io.daemon_config import load_daemon_config
from daemon.loop import open_daemon
from daemon.sim.link import LockstepLink, run_lockstep
from daemon.sim.stage import load_sim_config

A = np.asarray(paper.TABLE4_CASE_I)


class Ticks:
    """A recorder that keeps the tick records in memory."""

    def __init__(self) -> None:
        self.ticks = []

    def log_static(self, record) -> None:
        pass

    def wants_image(self) -> bool:
        return False

    def log_tick(self, record) -> None:
        self.ticks.append(record)

    def close(self, timeout_s: float = 5.0) -> None:
        pass


@pytest.fixture()
def session() -> Iterator:
    yield None  # no network: the daemon runs on its in-process ports


def _daemon(session, tmp_path, seed: int, sim: dict | None = None, **daemon_over):
    link = LockstepLink(load_sim_config(sim or {}), seed=seed)
    cfg, _ = load_daemon_config(None, {"calibration": {"matrix_file": str(tmp_path / "m.json"),
                                                       "characterization_file": ""}, **daemon_over})
    rec = Ticks()
    d = open_daemon(cfg, session, stage=link, recorder=rec, clock=link.clock.now, wall_ns=link.clock.wall_ns)
    return d, link, rec


def _idle(d) -> bool:
    return d.mode in ("idle", "fault")


PROCEDURE = (("home", b"", 50), ("identify", b"", 3000),
             ("align", b'{"target_px": [401.25, 238.5]}', 1000),
             ("align", b'{"target_px": [377.0, 250.75]}', 1000))


def _procedure(session, tmp_path, seed: int, ops=PROCEDURE):
    tmp_path.mkdir(parents=True, exist_ok=True)
    d, link, rec = _daemon(session, tmp_path, seed)
    run_lockstep(d, link, 5)
    results = []
    for op, body, budget in ops:
        d.submit(op, body)
        run_lockstep(d, link, 2)
        n = run_lockstep(d, link, budget, until=_idle)
        assert n < budget and d.mode == "idle", (op, d.mode, d.fault_reason)
        results.append({k: v for k, v in d.last_result.items() if k != "file"})  # the run's own folder
    d.shutdown()
    trace = [(r.tick, r.mode, r.counts, r.command and (r.command.vx, r.command.vy),
              r.vision and r.vision.center_px) for r in rec.ticks]
    return results, trace, link


def test_same_seed_same_ticks_bit_for_bit(session, tmp_path) -> None:
    res_a, trace_a, link = _procedure(session, tmp_path / "a", 5)
    res_b, trace_b, _ = _procedure(session, tmp_path / "b", 5)
    assert trace_a == trace_b and res_a == res_b
    _, trace_c, _ = _procedure(session, tmp_path / "c", 6, ops=PROCEDURE[:1])  # another seed: home suffices
    assert trace_c != trace_a[:len(trace_c)]
    ident, align2 = res_a[1], res_a[3]
    assert res_a[2]["success"]
    assert np.max(np.abs(np.asarray(ident["matrix"]) - A)) / np.abs(A).max() < 1e-3
    assert align2["success"] and np.all(np.abs(align2["residual_nm"]) <= 20.0)
    # the TRUE final error of the last alignment, from the simulator's ground truth
    truth = link.stage.truth().mark_center_px
    e_nm = np.linalg.solve(A, np.array([377.0, 250.75]) - np.asarray(truth)) * 1e3
    assert np.all(np.abs(e_nm) <= 20.0), e_nm


def test_camera_lost_mid_alignment_faults_after_the_frame_timeout(session, tmp_path) -> None:
    from daemon.control import identify_characteristic_matrix
    from daemon.io.calibration import save_characteristic_matrix

    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    tmp_path.mkdir(exist_ok=True)
    save_characteristic_matrix(tmp_path / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    d, link, rec = _daemon(session, tmp_path, 1)
    run_lockstep(d, link, 5)
    d.submit("align", b'{"target_px": [600.0, 300.0]}')  # long enough to be mid-way
    run_lockstep(d, link, 10)
    assert d.mode == "aligning"
    link.frames_enabled = False
    lost_at = d.status().tick
    run_lockstep(d, link, 100, until=_idle)
    assert d.mode == "fault" and "camera frames lost" in d.fault_reason
    # the fault comes at the configured timeout (0.5 s = 17 ticks of 30 ms), not before
    assert 0.5 / 0.03 - 2 <= d.status().tick - lost_at <= 0.5 / 0.03 + 3
    assert link.events[-1].kind == "stopped"  # 0 V commanded
    assert any("error: fault: camera frames lost" in e for r in rec.ticks for e in r.events)


def test_stage_gone_faults(session, tmp_path) -> None:
    d, link, _ = _daemon(session, tmp_path, 2)
    run_lockstep(d, link, 5)
    d.submit("home")
    link.alive = False
    run_lockstep(d, link, 50, until=_idle)
    assert d.mode == "fault" and "stage gone" in d.fault_reason


def test_each_procedure_reports_its_end_tagged_with_its_request(session, tmp_path) -> None:
    d, link, _ = _daemon(session, tmp_path, 3)
    run_lockstep(d, link, 3)
    req = d.submit("home")
    run_lockstep(d, link, 50, until=lambda d: d.last_result.get("request") == req.id)
    assert d.last_result == {"op": "home", "success": True, "reason": "", "pulses": 0, "counts": [0, 0],
                             "request": req.id}
    req = d.submit("identify")
    run_lockstep(d, link, 20)
    d.submit("stop")
    run_lockstep(d, link, 2)
    assert d.mode == "idle"
    assert d.last_result == {"op": "identify", "success": False, "reason": "stopped by the operator",
                             "request": req.id, "pulses": d.last_result["pulses"], "matrix": None,
                             "residual_rms_px": None, "condition_number": None}
    assert d.last_result["pulses"] > 0  # what it had sent when it was stopped


def test_a_result_has_the_same_keys_whether_it_succeeded_or_not(session, tmp_path) -> None:
    from daemon.control import identify_characteristic_matrix
    from daemon.io.calibration import save_characteristic_matrix

    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    tmp_path.mkdir(exist_ok=True)
    save_characteristic_matrix(tmp_path / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    d, link, _ = _daemon(session, tmp_path, 5)
    run_lockstep(d, link, 5)
    assert d.status().counters == {"vision_errors": 0, "decide_errors": 0, "record_errors": 0,
                                   "requests_refused": 0}  # every counter there from the start
    results = []
    for body, then in ((b'{"target_px": [401.25, 238.5]}', None), (b'{"target_px": [600.0, 300.0]}', "stop"),
                       (b'{"target_px": [600.0, 300.0]}', "frames")):
        req = d.submit("align", body)
        if then is not None:
            run_lockstep(d, link, 10)
            if then == "stop":
                d.submit("stop", b'{"reason": "E-stop"}')
            else:
                link.frames_enabled = False
        run_lockstep(d, link, 1000, until=lambda d, rid=req.id: d.last_result.get("request") == rid)
        results.append(dict(d.last_result))
        link.frames_enabled = True
        d.submit("reset")
        run_lockstep(d, link, 5)
    done, stopped, failed = results
    assert done["success"] and not stopped["success"] and not failed["success"]
    assert set(done) == set(stopped) == set(failed) >= {"op", "request", "success", "reason", "pulses",
                                                         "iterations", "residual_nm", "residual_px"}
    assert stopped["reason"] == "stopped by the operator: E-stop" and stopped["pulses"] > 0
    assert "camera frames lost" in failed["reason"] and failed["pulses"] > 0


def test_every_accepted_request_is_said_in_an_event_even_with_nothing_to_do(session, tmp_path) -> None:
    d, link, rec = _daemon(session, tmp_path, 6)
    run_lockstep(d, link, 3)
    assert d.mode == "idle"
    d.submit("reset")
    run_lockstep(d, link, 1)
    d.submit("stop", b'{"x": 1}')  # a stop with an odd body is still a stop
    run_lockstep(d, link, 1)
    d.submit("stop", b'{"reason": "end of shift"}')
    run_lockstep(d, link, 1)
    events = [e for r in rec.ticks[-3:] for e in r.events]
    assert events == ["info: reset: nothing to clear", "info: stop: 0 V, nothing was running",
                      "info: stop: 0 V, nothing was running (end of shift)"]


def test_a_stop_with_any_body_stops_an_alignment_at_once(session, tmp_path) -> None:
    from daemon.control import identify_characteristic_matrix
    from daemon.io.calibration import save_characteristic_matrix

    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    tmp_path.mkdir(exist_ok=True)
    save_characteristic_matrix(tmp_path / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    d, link, _ = _daemon(session, tmp_path, 7)
    run_lockstep(d, link, 5)
    for body in (b'{"x": 1}', b"null", b" ", b"\xff\xfe", b"x" * 5000):
        req = d.submit("align", b'{"target_px": [600.0, 300.0]}')
        run_lockstep(d, link, 8)
        assert d.mode == "aligning"
        stop = d.submit("stop", body)
        assert link.events[-1].kind == "stopped"  # 0 V before the reply
        run_lockstep(d, link, 1)
        assert d.mode == "idle" and d.last_result["request"] == req.id, body
        assert d.last_result["reason"] == "stopped by the operator"
        assert stop.ignored or body.strip() in (b"", b"null")


def test_stage_coming_and_going_is_said_once_each_time(session, tmp_path) -> None:
    d, link, rec = _daemon(session, tmp_path, 4)
    run_lockstep(d, link, 3)
    link.alive = False
    run_lockstep(d, link, 3)
    link.alive = True
    run_lockstep(d, link, 3)
    events = [e for r in rec.ticks for e in r.events if "stage" in e and ("up" in e or "gone" in e)]
    assert events == ["info: stage up", "warn: stage gone (liveliness token withdrawn)", "info: stage up"]
    assert d.mode == "idle"  # idle: nothing to stop, no fault latched
