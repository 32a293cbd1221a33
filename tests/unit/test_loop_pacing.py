"""Less work when less is needed, in lock-step: the status' publication rate and the loop's
early wake-up on a frame's arrival (``StatusPacer``, ``Wake``), on the simulated stage."""

from __future__ import annotations

import json

import numpy as np

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.clock import Deadlines
from daemon.io.daemon_config import load_daemon_config
from daemon.loop import Wake, open_daemon
from daemon.sim.link import LockstepLink, run_lockstep
from daemon.sim.stage import load_sim_config

A = np.asarray(paper.TABLE4_CASE_I)


class Statuses:
    """An operator endpoint that keeps what was published."""

    def __init__(self) -> None:
        self.published: list[dict] = []

    def publish_status(self, payload: bytes) -> None:
        self.published.append(json.loads(payload))

    def publish_event(self, payload: bytes) -> None:
        pass

    def close(self) -> None:
        pass


def _daemon(tmp_path, **over):
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    save_characteristic_matrix(tmp_path / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    cfg, _ = load_daemon_config(None, {"calibration": {"matrix_file": str(tmp_path / "m.json"),
                                                       "characterization_file": ""}, **over})
    link = LockstepLink(load_sim_config({}), seed=2)
    d = open_daemon(cfg, None, stage=link, clock=link.clock.now, wall_ns=link.clock.wall_ns)
    d.ports.endpoint = Statuses()
    run_lockstep(d, link, 5)
    return d, link, d.ports.endpoint


def test_idle_the_status_goes_out_at_its_rate_and_at_once_on_a_change(tmp_path) -> None:
    d, link, ep = _daemon(tmp_path)
    ep.published.clear()
    run_lockstep(d, link, 66)  # ~2 s idle at 5 Hz
    assert 8 <= len(ep.published) <= 12
    n = len(ep.published)
    d.submit("target", b'{"target_px": [390.0, 250.0]}')
    run_lockstep(d, link, 1)
    assert len(ep.published) == n + 1 and ep.published[-1]["target_px"] == [390.0, 250.0]
    d.submit("align")
    run_lockstep(d, link, 1)  # the mode changed: said at once
    assert ep.published[-1]["mode"] == "aligning"
    run_lockstep(d, link, 600, until=lambda d: d.mode != "aligning")
    assert ep.published[-1]["mode"] == "idle" and ep.published[-1]["last_result"]["success"]


def test_every_tick_publishes_with_the_rates_at_0(tmp_path) -> None:
    d, link, ep = _daemon(tmp_path, realtime={"idle_status_hz": 0.0, "busy_status_hz": 0.0})
    ep.published.clear()
    run_lockstep(d, link, 20)
    assert [s["tick"] for s in ep.published] == list(range(6, 26))


def test_a_frame_a_procedure_waits_for_wakes_the_loop_before_its_deadline(tmp_path) -> None:
    d, link, _ = _daemon(tmp_path)
    d.submit("align", b'{"target_px": [395.0, 252.0]}')
    now = [link.clock.now()]
    timer = Deadlines(d.config.period_s, clock=lambda: now[0])
    timer.start()
    wake = Wake(True, d.config.period_s, clock=lambda: now[0])
    rec = d.tick(0.0)  # takes the request: the procedure now waits for a frame exposed after it
    wake.arm(d, rec)
    assert d.mode == "aligning" and rec.command is None
    now[0] += 0.004
    wake.frame(type("F", (), {"seq": rec.frame_seq - 1})())  # an old frame: no wake-up
    now[0] += 0.006
    wake.frame(type("F", (), {"seq": rec.frame_seq + 1})())  # a new one
    deadline = timer.next_s
    assert wake.wait(timer) == 0.0 and wake.early == 1  # at once, on time
    assert timer.next_s == now[0] + d.config.period_s < deadline + d.config.period_s
    # a tick that sent a command is followed by a full period: nothing wakes it early
    rec = d.tick(0.0)
    for _ in range(50):
        if rec.command is not None:
            break
        link.advance(d.config.period_s)
        rec = d.tick(0.0)
    assert rec.command is not None and d.mode == "aligning"
    wake.arm(d, rec)
    wake.frame(type("F", (), {"seq": (rec.frame_seq or 0) + 1})())
    assert not wake._event.is_set()


def test_idle_a_request_wakes_the_loop(tmp_path) -> None:
    d, link, _ = _daemon(tmp_path)
    wake = Wake(True, d.config.period_s, clock=link.clock.now)
    d.admission.on_queued = wake.request
    wake.arm(d, d.tick(0.0))
    d.submit("target", b'{"target_px": [390.0, 250.0]}')
    timer = Deadlines(d.config.period_s, clock=link.clock.now)
    timer.start()
    assert wake.wait(timer) == 0.0 and wake.early == 1
