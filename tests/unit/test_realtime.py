"""The pure parts of the real-time work: phase budget statistics, the collector in the slack,
the standstill-frame decision, the ±5 nm controller in lock-step, ROI tracking against the full
search, the idle vision rate."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from daemon import paper
from daemon.control import CharacteristicMatrix, Positioner, StepModel, VisionMeasurement, run_positioning
from daemon.control.alignment import AlignmentConfig, AlignmentStepper, paper_positioner_factory
from daemon.control.factory import build_controllers, certify_frames, posterior_sd_um
from daemon.errors import ConfigError
from daemon.io.daemon_config import load_daemon_config
from daemon.io.realtime import PHASES, PhaseBudget, PhaseClock, RealtimeConfig, Slack
from daemon.sim import SimulatedStage
from daemon.vision import find_fiducial
from daemon.vision.track import Tracker, track_circle

A = np.asarray(paper.TABLE4_CASE_I)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


# ------------------------------------------------------------------------------ phase budget
def test_phase_budget_statistics_and_over_budget_counts() -> None:
    b = PhaseBudget({"sense": 2.0, "lateness": 0.5}, window=100, every=1)
    for i in range(100):
        b.add({"read": 0.01, "sense": 1.0 if i < 98 else 3.0, "lateness": 0.1 * (i % 10)})
    s = b.summary()
    assert set(s) == {*PHASES, "lateness"}
    assert s["sense"]["p50"] == 1.0 and s["sense"]["max"] == 3.0 and s["sense"]["over"] == 2
    assert s["sense"]["p99"] == pytest.approx(np.percentile([1.0] * 98 + [3.0] * 2, 99))
    assert s["lateness"]["over"] == 40  # 0.6 .. 0.9 ms, four of every ten
    assert s["read"]["over"] == 0 and s["read"]["budget"] == float("inf")
    # the window forgets, max_ever and over do not
    for _ in range(100):
        b.add({"sense": 1.0})
    s = b.summary()
    assert s["sense"]["max"] == 1.0 and s["sense"]["max_ever"] == 3.0 and s["sense"]["over"] == 2


def test_phase_budget_summary_is_cached_between_refreshes() -> None:
    b = PhaseBudget({}, window=10, every=5)
    b.add({"act": 1.0})
    first = b.summary()
    b.add({"act": 9.0})
    assert b.summary() is first  # not recomputed yet
    for _ in range(5):
        b.add({"act": 9.0})
    assert b.summary()["act"]["max"] == 9.0


def test_phase_clock_times_each_phase_and_keeps_the_last_record_phase() -> None:
    clock = FakeClock()
    pc = PhaseClock(clock, PhaseBudget({}, every=1))
    for tick in range(2):
        lap = pc.start(clock.t, lateness_s=0.0002)
        for k, dt in enumerate((0.001, 0.002, 0.003, 0.004, 0.005 + tick * 0.001)):
            clock.t += dt
            lap()
            if k == 3:  # during record: this tick's first four, the previous tick's record
                laps = pc.laps_ms()
        assert laps[:4] == pytest.approx((1.0, 2.0, 3.0, 4.0))
        assert laps[4] == pytest.approx(0.0 if tick == 0 else 5.0)
    s = pc.budget.summary()
    assert s["record"]["max"] == pytest.approx(6.0) and s["lateness"]["p50"] == pytest.approx(0.2)


# -------------------------------------------------------------------------------- the slack
def test_young_collection_waits_for_slack_and_is_timed() -> None:
    clock = FakeClock()
    cfg = RealtimeConfig(gc_in_slack=True, gc_min_slack_ms=5.0, demote_every=0)
    slack = Slack(cfg, None, clock, gc_threshold=10)
    was = gc.isenabled()
    gc.disable()
    try:
        gc.collect()
        junk = [[i] for i in range(50)]  # young objects: due (> 10), not forced (< 20 x 10)
        slack.run(next_deadline_s=clock.t + 0.001)  # 1 ms of slack: not now
        assert sum(slack.collections) == 0
        slack.run(next_deadline_s=clock.t + 0.010)  # 10 ms: now
        assert sum(slack.collections) == 1 and slack.summary()["gc_max_ms"] >= 0.0
        del junk
    finally:
        if was:
            gc.enable()


def test_malloc_trim_runs_in_the_slack_at_its_period() -> None:
    from daemon.io.memory import set_arena_max

    clock = FakeClock()
    cfg = RealtimeConfig(gc_in_slack=False, gc_min_slack_ms=5.0, demote_every=0, malloc_trim_s=60.0)
    slack = Slack(cfg, None, clock)
    slack.run(next_deadline_s=clock.t + 0.010)
    assert slack.summary()["malloc_trims"] == 0  # not due yet
    clock.t += 61.0
    slack.run(next_deadline_s=clock.t + 0.001)  # due, but 1 ms of slack: not now
    assert slack.summary()["malloc_trims"] == 0
    slack.run(next_deadline_s=clock.t + 0.010)
    slack.run(next_deadline_s=clock.t + 0.010)  # once per period
    assert slack.summary()["malloc_trims"] == 1 and slack.summary()["malloc_trim_max_ms"] >= 0.0
    never = Slack(RealtimeConfig(demote_every=0, malloc_trim_s=0.0), None, clock)  # 0 = never
    clock.t += 1e5
    never.run(next_deadline_s=clock.t + 0.010)
    assert never.summary()["malloc_trims"] == 0
    assert set_arena_max(0) is False  # 0 leaves glibc's default


def test_realtime_config_checks() -> None:
    with pytest.raises(ConfigError, match="others_priority"):
        RealtimeConfig(policy="fifo", priority=20, others_priority=20)
    with pytest.raises(ConfigError, match="realtime.priority"):
        RealtimeConfig(priority=100)
    cfg, _ = load_daemon_config(None, {"realtime": {"policy": "rr", "cpus": [1], "idle_vision_hz": 2.0}})
    assert cfg.realtime.policy == "rr" and cfg.realtime.cpus == (1,) and cfg.realtime.idle_vision_hz == 2.0


def test_idle_vision_rate() -> None:
    from daemon.loop import Sensing

    cfg, _ = load_daemon_config(None, {"realtime": {"idle_vision_hz": 5.0}})
    s = Sensing(cfg)
    frames = [i * (1 / 30) for i in range(31)]  # one second of frames
    assert sum(s.due(t, busy=False) for t in frames) == 6  # 0, 0.2, ... 1.0 s
    assert all(s.due(t, busy=True) for t in frames)  # a procedure: every frame


# ------------------------------------------------------------------ standstill-frame decision
def _stepper(**cfg) -> AlignmentStepper:
    return AlignmentStepper(CharacteristicMatrix.from_matrix(A), (383.5, 246.5), paper_positioner_factory(),
                            AlignmentConfig(tolerance_um=0.02, margin_um=0.002, frames_per_measurement=4, **cfg))


def test_standstill_frames_end_when_the_decision_is_certain() -> None:
    st = _stepper()
    cov_1nm = np.eye(2) * (0.001 * 3.5) ** 2  # ~1 nm through the matrix
    centre = np.array([383.5, 246.5])
    assert st.decided(centre - A @ [0.5, 0.0], cov_1nm)  # 500 nm off: move, one frame is enough
    assert st.decided(centre - A @ [0.002, 0.030], cov_1nm)  # one axis certainly out: move
    assert not st.decided(centre - A @ [0.002, -0.003], cov_1nm)  # inside: the end takes all frames
    assert not st.decided(centre - A @ [0.0185, 0.0], cov_1nm)  # at the band's edge: more frames
    assert not st.decided(centre - A @ [0.030, 0.0], cov_1nm * 100)  # out, but not certainly


def test_adaptive_frames_take_one_frame_far_from_the_band_and_all_at_its_edge() -> None:
    class Mark:
        found, reason = True, ""

        def __init__(self, c, sd_px):
            self.center_px, self.covariance_px2 = tuple(c), ((sd_px**2, 0.0), (0.0, sd_px**2))

    centre = np.array([383.5, 246.5])
    far = _stepper()
    assert not isinstance(far.next((0, 0), Mark(centre - A @ [0.3, 0.2], 0.003)), type(None))
    assert far.pulses == 1  # measured on one frame, first pulse out
    edge = _stepper()
    for k in range(3):
        edge.next((0, 0), Mark(centre - A @ [0.0175, 0.0], 0.01))
        assert edge.pulses == 0  # still measuring
    edge.next((0, 0), Mark(centre - A @ [0.0175, 0.0], 0.01))
    assert edge.result is not None or edge.pulses == 1  # the fourth frame ends it either way


# ------------------------------------------------------------------------- ±5 nm, lock-step
def _five_nm_run(seed: int, trials: int) -> tuple[list[int], np.ndarray]:
    stage = SimulatedStage.from_config(None, seed=seed)
    rng = np.random.default_rng(seed + 1)
    cfg = stage.config.stage
    models = tuple(StepModel.from_table([(v, m, s, stage.step_stats(i, v)[2]) for v, m, s in ax.profile], axis=n)
                   for i, (n, ax) in enumerate((("x", cfg.x), ("y", cfg.y))))
    sd_um, tol = 0.0014, 0.005
    ctrls, comps = build_controllers("greedy", models, tol, confidence=0.99, vision_sd_um=sd_um)
    cov = ((sd_um**2, 0.0), (0.0, sd_um**2))

    def vision() -> VisionMeasurement:
        p = stage.truth().position_um
        return VisionMeasurement((p[0] + rng.normal(0, sd_um), p[1] + rng.normal(0, sd_um)), cov)

    pulses, final = [], []
    for _ in range(trials):
        target = np.array([1000.0, -500.0]) + rng.uniform(0, 0.02, 2)
        stage.set_true_position(*(target + rng.uniform(-0.5, 0.5, 2)))
        r = run_positioning(stage, Positioner(tuple(target), ctrls, models, compensators=comps, max_pulses=300), vision)
        pulses.append(r.pulses)
        final.append(target - np.asarray(stage.truth().position_um))
    return pulses, np.abs(np.asarray(final))


def test_five_nm_controller_in_lockstep_reproducible_and_truly_inside() -> None:
    assert certify_frames(0.005, 0.99, 0.02, 0.0014) > 1  # plans several frames per landing
    assert certify_frames(0.020, 0.995, 0.02, 0.002) == 1  # nothing changes at ±20 nm
    assert posterior_sd_um(0.02, 0.0014, 4) < posterior_sd_um(0.02, 0.0014, 1)
    pulses, final = _five_nm_run(11, 60)
    assert (pulses, final.tolist()) == tuple(x if i == 0 else x.tolist() for i, x in enumerate(_five_nm_run(11, 60)))
    inside = np.all(final <= 0.005, axis=1)
    assert inside.mean() >= 0.95, (inside.mean(), final.max())
    assert np.median(pulses) <= 40


# ------------------------------------------------------------------------------ ROI tracking
def test_roi_tracking_equals_the_full_search() -> None:
    stage = SimulatedStage.from_config(None, seed=4)
    rng = np.random.default_rng(4)
    img, _ = stage.frame()
    last = find_fiducial(img)
    d_track, d_full = [], []
    for _ in range(12):
        stage.set_true_position(*rng.uniform(-1.0, 1.0, 2))
        img, truth = stage.frame()
        full = find_fiducial(img)
        tracked = track_circle(img, last)
        assert tracked.found, tracked.reason
        assert abs(tracked.radius_px - full.radius_px) < 0.15  # one pass after a move: ~d²/4R low
        d_track.append(np.subtract(tracked.center_px, truth.center_px))
        d_full.append(np.subtract(full.center_px, truth.center_px))
        assert np.all(np.isfinite(tracked.covariance)) and tracked.covariance[0, 0] > 0
        last = tracked
    rms_t, rms_f = np.sqrt(np.mean(np.square(d_track))), np.sqrt(np.mean(np.square(d_full)))
    assert rms_t < 2.0 * rms_f + 0.002, (rms_t, rms_f)  # the same precision, full-frame coordinates


def test_tracker_falls_back_to_the_full_search_when_the_mark_jumps() -> None:
    stage = SimulatedStage.from_config(None, seed=5)
    tr = Tracker()
    first = tr.find(stage.frame()[0])
    assert first.found and tr.searched == 1 and tr.tracked == 0
    tr.find(stage.frame()[0])
    assert tr.tracked == 1
    stage.set_true_position(15.0, -10.0)  # ~50 px: outside the tracking window
    img, truth = stage.frame()
    far = tr.find(img)
    assert far.found and tr.searched == 2
    assert np.allclose(far.center_px, truth.center_px, atol=0.05)
    assert not tr.find(np.zeros_like(img)).found and tr.last is None  # lost: search next time


# --------------------------------------------------- the daemon in lock-step, less work on
def _lockstep_align(tmp_path, seed: int):
    from daemon.control import identify_characteristic_matrix
    from daemon.io.calibration import save_characteristic_matrix
    from daemon.loop import open_daemon
    from daemon.sim.link import LockstepLink, run_lockstep
    from daemon.sim.stage import load_sim_config

    tmp_path.mkdir(parents=True, exist_ok=True)
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    save_characteristic_matrix(tmp_path / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    cfg, _ = load_daemon_config(None, {"calibration": {"matrix_file": str(tmp_path / "m.json"), "characterization_file": ""},
                                       "realtime": {"idle_vision_hz": 5.0, "roi_tracking": True}})

    class Ticks:
        def __init__(self):
            self.ticks = []

        def log_static(self, r):
            pass

        def wants_image(self):
            return False

        def log_tick(self, r):
            self.ticks.append(r)

        def close(self, timeout_s=5.0):
            pass

    link, rec = LockstepLink(load_sim_config({}), seed=seed), Ticks()
    d = open_daemon(cfg, None, stage=link, recorder=rec, clock=link.clock.now, wall_ns=link.clock.wall_ns)
    run_lockstep(d, link, 20)
    idle_visions = sum(r.vision is not None for r in rec.ticks)
    d.submit("align", b'{"target_px": [390.0, 240.0]}')
    run_lockstep(d, link, 400, until=lambda d: d.mode in ("idle", "fault") and d._procedure is None and d._tick > 22)
    trace = [(r.tick, r.mode, r.counts, r.command and (r.command.vx, r.command.vy), r.vision and r.vision.center_px)
             for r in rec.ticks]
    return d, trace, idle_visions, d.sensing.tracker


def test_lockstep_daemon_with_idle_rate_and_tracking_is_reproducible(tmp_path) -> None:
    d, trace_a, idle_visions, tracker = _lockstep_align(tmp_path / "a", 3)
    _, trace_b, _, _ = _lockstep_align(tmp_path / "b", 3)
    assert trace_a == trace_b
    assert d.last_result["success"], d.last_result
    assert idle_visions <= 5  # 20 idle ticks (0.6 s) at 5 Hz, not 20
    assert tracker.tracked > tracker.searched >= 1  # found once, then tracked
    st = d.status()
    assert set(st.phases_ms) >= {"read", "sense", "decide", "act", "record", "lateness", "gc"}
