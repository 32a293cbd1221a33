"""Replay: a lock-step recording (real Rerun file) re-run through the same control code.

The recording is made by the daemon with the real recorder; ``daemon.replay`` reads it with
Rerun's reader and feeds every tick back. Two short alignments on a known matrix keep it fast.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest

from daemon import paper
from daemon.cli import main
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.daemon_config import load_daemon_config
from daemon.io.recording import Recorder
from daemon.io.replay_record import SCHEMA, VERSION, read_recording
from daemon.loop import open_daemon, static_record
from daemon.replay import ReplayLink, replay_recording
from daemon.sim.link import LockstepLink, run_lockstep
from daemon.sim.stage import load_sim_config

A = np.asarray(paper.TABLE4_CASE_I)
TARGETS = ((401.25, 238.5), (377.0, 250.75))


def record_lockstep(tmp: Path, controller: str = "paper", seed: int = 4, frames: bool = True) -> Path:
    """A lock-step daemon aligning twice on a known matrix, recorded to ``tmp/run.rrd``."""
    tmp.mkdir(parents=True, exist_ok=True)
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    save_characteristic_matrix(tmp / "m.json", identify_characteristic_matrix(moves, moves @ A.T), {"station": "sim1"})
    link = LockstepLink(load_sim_config({}), seed=seed)
    cfg, text = load_daemon_config(None, {"calibration": {"matrix_file": str(tmp / "m.json"),
                                                          "characterization_file": ""},
                                          "align": {"controller": controller}})
    rec = Recorder({"path": str(tmp / "run.rrd"), "image_every_n": 0, "blueprint": False,
                    "decision_frames": frames}, station="sim1")
    d = open_daemon(cfg, None, stage=link, recorder=rec, config_text=text, clock=link.clock.now,
                    wall_ns=link.clock.wall_ns)
    rec.log_static(static_record(d))
    with contextlib.redirect_stdout(io.StringIO()):
        run_lockstep(d, link, 3)
        for x, y in TARGETS:
            d.submit("align", f'{{"target_px": [{x}, {y}]}}'.encode())
            run_lockstep(d, link, 2)
            run_lockstep(d, link, 600, until=lambda d: d.mode in ("idle", "fault"))
            assert d.mode == "idle" and d.last_result["success"], d.last_result
        run_lockstep(d, link, 3)
        d.shutdown()
    return tmp / "run.rrd"


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory) -> Path:
    return record_lockstep(tmp_path_factory.mktemp("paper"))


def test_the_recording_holds_what_each_tick_decided_from(paper_run) -> None:
    rec = read_recording(paper_run)
    assert rec.static["schema"] == SCHEMA and rec.static["v"] == VERSION
    assert rec.static["software"].startswith("nanoalign ") and rec.static["matrix_json"]
    assert rec.static["config"]["align"]["controller"] == "paper" and rec.static["simulation"]["seed"] == 4
    assert not rec.gaps and rec.ticks[0]["tick"] == 1
    t = next(t for t in rec.ticks if t["command"])
    assert set(t["state"]) >= {"seq", "stamp_ns", "counts", "at_min", "at_max", "homed", "output_v", "cmd_seq",
                               "pulses", "fault", "owner"}
    taken = [q for t in rec.ticks for q in t["requests"]]
    assert [(q["op"], q["id"], tuple(q["target_px"])) for q in taken] == [("align", 1, TARGETS[0]),
                                                                          ("align", 2, TARGETS[1])]
    # decision frames, lossless, only for frames a decision was taken on
    assert rec.frames and all(rec.ticks[k - 1]["decision_frame"] for k in rec.frames)
    assert len(rec.frames) < sum(1 for t in rec.ticks if t["vision"])
    img = next(iter(rec.frames.values()))
    assert img.dtype == np.uint8 and img.shape == (494, 768)


def test_replay_of_a_lockstep_recording_has_no_divergence(paper_run) -> None:
    report = replay_recording(paper_run, vision=True)
    assert report.first is None and report.divergences == 0, report.lines()
    assert report.replayed_pulses == report.recorded_pulses > 0
    assert report.vision["frames"] > 0 and report.vision["max_px"] == 0.0 and report.vision["found_differs"] == 0
    assert [r["recorded"] == r["replayed"] for r in report.results] == [True, True]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["replay", str(paper_run)]) == 0
    assert out.getvalue().strip().splitlines()[-1] == f"{report.ticks} ticks, 0 divergences " \
                                                      f"({report.replayed_pulses} pulses, as recorded)"


def test_a_paper_recording_replayed_with_greedy_reports_what_changes(paper_run, tmp_path) -> None:
    (tmp_path / "greedy.toml").write_text('[align]\ncontroller = "greedy"\n')
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["replay", str(paper_run), "--config", str(tmp_path / "greedy.toml")]) == 0
    text = out.getvalue()
    assert "what-if: align.controller: 'paper' -> 'greedy'" in text
    assert "first divergence at tick" in text and "recorded pulse" in text and "replayed pulse" in text
    assert "what-if mode: re-simulated from the recorded start on the recorded simulated stage (seed 4)" in text
    report = replay_recording(paper_run, {"align": {"controller": "greedy"}})
    w = report.whatif
    # re-simulated with the recorded config, the lock-step run comes back bit for bit
    assert {k: v for k, v in w["baseline"]["results"].items()} .keys() == w["recorded"].keys()
    for rid, r in w["recorded"].items():
        assert {k: w["baseline"]["results"][rid][k] for k in r} == r
    assert w["whatif"]["pulses"] != w["baseline"]["pulses"]
    assert all(r["success"] and "true_error_nm" in r for r in w["whatif"]["results"].values())


def test_replay_link_gives_pulses_the_recorded_sequence_number() -> None:
    link = ReplayLink("d-1")
    tick = {"state": {"seq": 1, "stamp_ns": 5, "t_s": 0.0, "counts": [0, 0], "um_per_count": 0.02,
                      "at_min": [False, False], "at_max": [False, False], "homed": True, "output_v": [0.0, 0.0],
                      "cmd_seq": 6, "pulses": 0, "fault": "", "owner": "d-1"},
            "alive": True, "frame": {"seq": 3, "stamp_ns": 4, "size_px": [64, 48]},
            "stage_events": [{"seq": 1, "stamp_ns": 5, "kind": "expired", "message": "late", "cmd_seq": 6,
                              "src": "d-1", "reason": "expired"}],
            "command": {"seq": 7, "op": "pulse", "vx": 0.5, "vy": 0.0, "on_s": 0.01, "ttl_s": 0.1}}
    link.load(tick)
    assert link.frame.image.shape == (48, 64) and link.state.counts == (0, 0)
    assert link.stop() == 1 and link.pulse(0.5, 0.0) == 7 and link.stop() == 8
    assert link.dropped(6).kind == "expired"


def test_a_command_that_differs_from_the_recording_is_the_first_divergence(paper_run) -> None:
    rec = read_recording(paper_run, frames=False)
    t = [t for t in rec.ticks if t["command"] and t["command"]["op"] == "pulse"][3]
    t["command"]["vx"] = 0.123  # as if the recorded daemon had decided otherwise
    report = replay_recording(rec)
    assert report.first is not None and report.first.tick == t["tick"]
    assert report.first.recorded["vx"] == 0.123 and report.first.replayed["vx"] != 0.123
    assert "same inputs, another command" in report.first.why
    assert report.lines()[0].startswith(f"first divergence at tick {t['tick']} (mode recorded aligning")
