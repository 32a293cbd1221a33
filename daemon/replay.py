"""``nanoalign replay RUN.rrd``: re-run a recording through the same control code and compare.

A recording holds what every tick decided from (``daemon.io.replay_record``; docs/recording.md).
``replay_recording`` feeds it, tick by tick, into a real ``Daemon`` (``open_daemon(config, None,
stage=ReplayLink(...))``: the same mode machine, procedures and supervisor, no sockets), on the
recorded clock and stamps, with the recorded requests submitted before the tick that took them
and the recorded vision results handed in through ``Ports.vision``; every command the replay
would send is compared with the recorded one. ``vision=True`` re-runs vision on the recorded
decision frames instead and reports the centre differences.

A what-if (``overrides``: another controller, other settings) replays the recorded inputs until
its first different decision — after that the recorded stage states no longer follow its
commands — and then re-simulates the whole run from the recorded start on the simulated stage
(``LockstepLink`` with the recorded seed and SimConfig when the station was simulated, the
default simulator otherwise), once with the recorded configuration and once with the what-if,
with the recorded requests at their recorded ticks: pulses, results and the simulator's TRUE
final error side by side.
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daemon import __version__
from daemon.errors import NanoalignError
from daemon.io import messages as msg
from daemon.io.daemon_config import DaemonConfig, load_daemon_config
from daemon.io.replay_record import Recording, read_recording, vision_result
from daemon.io.stage_client import StageCommands
from daemon.schema import merge


class ReplayLink(StageCommands):
    """A stage link that plays back recorded ticks: ``load(tick)`` sets the state, frame,
    liveliness and stage events the tick read; commands sent are kept in ``sent``. A pulse or
    home gets the recorded command's sequence number (so the recorded states confirm it)."""

    def __init__(self, src: str = ""):
        self.src = src
        self.state: msg.StageState | None = None
        self.frame: msg.Frame | None = None
        self.alive = False
        self.events: collections.deque[msg.StageEvent] = collections.deque(maxlen=1000)
        self.sent: list[tuple[int, str, float, float, float]] = []
        self._seq = 0
        self._hint: int | None = None

    def load(self, tick: Mapping[str, Any], image: np.ndarray | None = None) -> None:
        s = tick.get("state")
        self.state = None if s is None else msg.StageState(**{
            **s, **{k: tuple(s[k]) for k in ("counts", "at_min", "at_max", "output_v")}})
        self.alive = bool(tick.get("alive"))
        f = tick.get("frame")
        if f is None:
            self.frame = None
        elif self.frame is None or self.frame.seq != f["seq"] or image is not None:
            w, h = f["size_px"]
            img = image if image is not None else np.broadcast_to(np.zeros((), np.uint8), (h, w))
            self.frame = msg.Frame(seq=f["seq"], stamp_ns=f["stamp_ns"], image=img)
        for e in tick.get("stage_events", ()):
            self.events.append(msg.StageEvent(**{k: e[k] for k in ("seq", "stamp_ns", "kind", "message", "cmd_seq",
                                                                   "src", "reason")}))
        cmd = tick.get("command")
        self._hint = cmd["seq"] if cmd and cmd["op"] != "stop" else None

    def send(self, op: str, vx: float = 0.0, vy: float = 0.0, on_s: float = 0.010, ttl_s: float = 0.1) -> int:
        if op != "stop" and self._hint is not None:
            seq, self._hint = self._hint, None
        else:
            seq = self._seq + 1
        self._seq = max(self._seq, seq)
        self.sent.append((seq, op, vx, vy, on_s))
        return seq

    def close(self) -> None:
        pass


@dataclass
class Divergence:
    tick: int
    mode_recorded: str
    mode_replayed: str
    recorded: dict[str, Any] | None  # the recorded command (op, vx, vy, on_s), or None
    replayed: dict[str, Any] | None
    why: str

    def __str__(self) -> str:
        return (f"first divergence at tick {self.tick} (mode recorded {self.mode_recorded}, replayed "
                f"{self.mode_replayed}): recorded {_cmd_text(self.recorded)}, replayed {_cmd_text(self.replayed)}; "
                f"why: {self.why}")


@dataclass
class ReplayReport:
    path: str
    ticks: int
    divergences: int
    first: Divergence | None
    recorded_pulses: int
    replayed_pulses: int
    results: list[dict[str, Any]]  # per procedure: {"request", "op", "recorded", "replayed"}
    notes: list[str] = field(default_factory=list)
    vision: dict[str, Any] | None = None  # --vision: frames re-run, centre differences (px)
    whatif: dict[str, Any] | None = None  # --config: the re-simulation

    def lines(self) -> list[str]:
        out = list(self.notes)
        if self.vision is not None:
            v = self.vision
            out.append(f"vision re-run on {v['frames']} recorded decision frames: centre differences max "
                       f"{v['max_px']:.3g} px, RMS {v['rms_px']:.3g} px, found differs on {v['found_differs']}")
        if self.first is None:
            out.append(f"{self.ticks} ticks, 0 divergences ({self.replayed_pulses} pulses, as recorded)")
        else:
            out.append(str(self.first))
            out.append(f"{self.ticks} ticks, {self.divergences} divergences (ticks whose command or mode differ; after "
                       f"the first, the recorded stage states no longer follow the replayed commands)")
        if self.whatif is not None:
            out += whatif_lines(self.whatif)
        return out


def _cmd(c: Mapping[str, Any] | None) -> dict[str, Any] | None:
    return None if c is None else {k: c[k] for k in ("op", "vx", "vy", "on_s")}


def _cmd_text(c: Mapping[str, Any] | None) -> str:
    if c is None:
        return "no command"
    if c["op"] != "pulse":
        return c["op"]
    return f"pulse ({c['vx']:+.4f}, {c['vy']:+.4f}) V for {c['on_s'] * 1e3:g} ms"


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(recorded: Mapping[str, Any], replayed: Mapping[str, Any]) -> list[str]:
    """``key: recorded -> replayed`` for every setting that differs (calibration paths aside)."""
    a, b = _flat(recorded), _flat(replayed)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and not k.startswith(("calibration.", "recording."))]


def _body(q: Mapping[str, Any]) -> bytes:
    if q.get("target_px") is not None:
        return json.dumps({"target_px": list(q["target_px"])}).encode()
    if q.get("repetitions") is not None:
        return json.dumps({"repetitions": q["repetitions"]}).encode()
    return b""


class _Workdir:
    """A temporary folder holding the recorded calibration files, for the replayed daemon."""

    def __init__(self, static: Mapping[str, Any]):
        self._tmp = tempfile.TemporaryDirectory(prefix="nanoalign-replay-")
        root = Path(self._tmp.name)
        self.matrix, self.characterization = root / "matrix.json", root / "characterization.json"
        if static.get("matrix_json"):
            self.matrix.write_text(static["matrix_json"], encoding="utf-8")
        if static.get("characterization_json"):
            self.characterization.write_text(static["characterization_json"], encoding="utf-8")

    def config(self, raw: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> DaemonConfig:
        over = merge(dict(overrides or {}), {
            "calibration": {"matrix_file": str(self.matrix), "characterization_file": str(self.characterization)},
            "recording": {"enabled": False}})
        return load_daemon_config(raw, over)[0]

    def close(self) -> None:
        self._tmp.cleanup()


def recorded_config(static: Mapping[str, Any]) -> dict[str, Any]:
    raw = static.get("config")
    if raw is None:
        raise NanoalignError("the recording holds no effective configuration (replay schema too old)")
    return raw


def replay_recording(path: str | Path | Recording, overrides: Mapping[str, Any] | None = None,
                     vision: bool = False, resimulate: bool | None = None) -> ReplayReport:
    """Replay a recording (see the module's docstring); ``overrides``: a what-if configuration
    merged over the recorded one; ``resimulate`` (default: when there are overrides) adds the
    re-simulation on the simulated stage."""
    from daemon.loop import locate, open_daemon, vision_record

    rec = path if isinstance(path, Recording) else read_recording(path, frames=vision)
    static, ticks = rec.static, rec.ticks
    raw = recorded_config(static)
    work = _Workdir(static)
    notes: list[str] = []
    if static.get("software") and static["software"] != f"nanoalign {__version__}":
        notes.append(f"recorded with {static['software']}, replayed with nanoalign {__version__}")
    changes: list[str] = []
    try:
        config = work.config(raw, overrides)
        changes = config_changes(raw, json.loads(json.dumps(_asdict(config))))
        if changes:
            notes.append("what-if: " + "; ".join(changes))
        if rec.truncated:
            notes.append(f"the recording has no footer (its writer was killed): replaying its "
                         f"{len(ticks)} complete ticks")
        if rec.gaps:
            ticks = [t for t in ticks if t["tick"] < rec.gaps[0]]
            notes.append(f"the recording misses tick {rec.gaps[0]} ({len(rec.gaps)} ticks missing: dropped by the "
                         f"recorder): replayed up to tick {rec.gaps[0] - 1}")
        if not ticks:
            raise NanoalignError(f"{rec.path}: no complete tick recorded")
        cur: dict[str, Any] = ticks[0]
        link = ReplayLink(static.get("stage_src", ""))
        vdiff: list[tuple[float, bool]] = []

        prev: list[Any] = [None]  # the vision result before this tick's: what the ROI tracker started from

        def replay_vision(frame, vcfg, keep):
            result = vision_result(cur.get("vision"))
            before, prev[0] = prev[0], result
            if vision and cur["tick"] in rec.frames and frame.seq == cur["frame"]["seq"]:
                # the same method as when recorded: tracked around the previous result, or the full search
                rerun, vrec = (track(frame, before, vcfg) if cur.get("tracked") and before is not None
                               else locate(frame, vcfg, keep))
                if result is not None:
                    d_px = float(np.hypot(*(np.asarray(rerun.center_px) - np.asarray(result.center_px)))) \
                        if rerun.found and result.found else 0.0
                    vdiff.append((d_px, rerun.found != result.found))
                return rerun, vrec
            if result is None:  # recorded without a vision result (should not happen): sense again
                return locate(frame, vcfg, keep)
            return result, vision_record(frame.seq, result, 0.0)

        d = open_daemon(config, None, stage=link, clock=lambda: cur["t_s"], wall_ns=lambda: cur["stamp_ns"])
        d.ports.vision = replay_vision
        d._tick = ticks[0]["tick"] - 1
        if ticks[0]["tick"] != 1:
            notes.append(f"the recording starts at tick {ticks[0]['tick']}: the daemon's state before it is not "
                         f"recorded; replayed as if it started there")
        first: Divergence | None = None
        divergences = rec_pulses = rep_pulses = 0
        results: dict[int, dict[str, Any]] = {}
        for t in ticks:
            cur = t
            link.load(t, rec.frames.get(t["tick"]) if vision else None)
            refused = []
            for q in t.get("requests", ()):
                try:
                    d.submit(q["op"], _body(q), q.get("who", ""))
                except NanoalignError as exc:
                    refused.append(f"request {q['id']} ({q['op']}) refused in the replay: {exc}")
            out = d.tick(t.get("lateness_ms", 0.0) / 1e3)
            a, b = _cmd(t.get("command")), _cmd(out.command.__dict__ if out.command else None)
            rec_pulses += a is not None and a["op"] == "pulse"
            rep_pulses += b is not None and b["op"] == "pulse"
            _collect(results, t.get("last_result"), "recorded")
            _collect(results, d.last_result, "replayed")
            if a != b or out.mode != t["mode"] or refused:
                divergences += 1
                if first is None:
                    first = Divergence(t["tick"], t["mode"], out.mode, a, b,
                                       _why(t, out, refused, changes, static.get("software", "")))
        d.shutdown()
        report = ReplayReport(rec.path, len(ticks), divergences, first, rec_pulses, rep_pulses,
                              [results[k] for k in sorted(results)], notes)
        if vision:
            ds = [x for x, _ in vdiff]
            report.vision = {"frames": len(vdiff), "max_px": max(ds, default=0.0),
                             "rms_px": float(np.sqrt(np.mean(np.square(ds)))) if ds else 0.0,
                             "found_differs": sum(f for _, f in vdiff)}
        if resimulate if resimulate is not None else bool(overrides):
            report.whatif = resimulate_whatif(rec, work, raw, overrides or {})
        return report
    finally:
        work.close()


def track(frame, last, config):
    """The ROI tracker's measurement of ``frame`` around ``last`` (``daemon.vision.track``), as the
    daemon's ``Sensing`` makes it: (result, vision record)."""
    from daemon.loop import vision_record
    from daemon.vision.track import track_circle

    a = time.perf_counter()
    out = track_circle(frame.image, last, config)
    return out, vision_record(frame.seq, out, (time.perf_counter() - a) * 1e3)


def _asdict(config: DaemonConfig) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(config)


def _collect(results: dict[int, dict[str, Any]], result: Mapping[str, Any] | None, side: str) -> None:
    if not result or "request" not in result:
        return
    entry = results.setdefault(int(result["request"]), {"request": result["request"], "op": result.get("op")})
    entry[side] = _summary(result)


def _summary(r: Mapping[str, Any]) -> dict[str, Any]:
    return {k: r[k] for k in ("success", "pulses", "residual_nm", "reason") if k in r}


def _why(t: Mapping[str, Any], out, refused: list[str], changes: list[str], software: str) -> str:
    """Why the tick decided differently, as far as the record tells."""
    a, b = _cmd(t.get("command")), _cmd(out.command.__dict__ if out.command else None)
    parts = list(refused)
    rec_ev, rep_ev = list(t.get("events", ())), list(out.events)
    if rec_ev != rep_ev:
        only_rec = [e for e in rec_ev if e not in rep_ev]
        only_rep = [e for e in rep_ev if e not in rec_ev]
        if only_rec:
            parts.append(f"recorded events {only_rec}")
        if only_rep:
            parts.append(f"replayed events {only_rep}")
    if out.mode != t["mode"]:
        parts.append(f"the replay is in mode {out.mode}, the recording in {t['mode']}")
    if a is not None and b is not None and a["op"] == b["op"] == "pulse" and changes:
        parts.append("the same observation, another decision: " + "; ".join(changes))
    elif changes:
        parts.append("settings differ: " + "; ".join(changes))
    if not parts:
        parts.append(f"same inputs, another command: the control code differs from the recording's "
                     f"({software or 'an older nanoalign'}; replayed with nanoalign {__version__})")
    return "; ".join(parts)


# -------------------------------------------------------------------------------- re-simulation
def _sim_config(static: Mapping[str, Any]) -> tuple[Any, int, str]:
    from daemon.sim.stage import load_sim_config

    sim = static.get("simulation")
    if sim:
        return load_sim_config(sim["config"]), int(sim["seed"]), f"the recorded simulated stage (seed {sim['seed']})"
    return load_sim_config(None), 0, ("the default simulated stage, seed 0 (the station's stage ran in its own process: its "
                                     "setup is not in the recording)")


def resimulate(rec: Recording, config: DaemonConfig, max_ticks: int | None = None) -> dict[str, Any]:
    """Run the recorded request schedule on a fresh lock-step simulated stage, from the recorded
    start position; requests refused because the run is still busy are retried every tick.
    Returns per-request results (with the simulator's TRUE final error of alignments) and pulses."""
    from daemon.loop import open_daemon
    from daemon.sim.link import LockstepLink

    sim_cfg, seed, _ = _sim_config(rec.static)
    link = LockstepLink(sim_cfg, seed=seed)
    first_state = next((t["state"] for t in rec.ticks if t.get("state")), None)
    if first_state is not None and tuple(first_state["counts"]) != tuple(link.state.counts):
        q = first_state["um_per_count"]
        link.stage.set_true_position(first_state["counts"][0] * q, first_state["counts"][1] * q)
        link.advance(0.0)
    d = open_daemon(config, None, stage=link, clock=link.clock.now, wall_ns=link.clock.wall_ns)
    a_true = np.asarray(sim_cfg.camera.image_from_stage, dtype=float)
    schedule = collections.deque((t["tick"], q) for t in rec.ticks for q in t.get("requests", ()))
    last_tick = rec.ticks[-1]["tick"] if rec.ticks else 0
    limit = max_ticks or max(3 * last_tick, last_tick + 3000)
    results: dict[int, dict[str, Any]] = {}
    ids: dict[int, int] = {}  # replayed request id -> recorded id
    pulses, delayed, dropped = 0, 0, []
    period = config.period_s
    tick = 0
    for tick in range(1, limit + 1):
        while schedule and schedule[0][0] <= tick:
            at, q = schedule[0]
            try:
                req = d.submit(q["op"], _body(q))
            except NanoalignError as exc:
                if "busy" in str(exc) or "starts at the next tick" in str(exc):
                    delayed += at == tick
                    break  # retried next tick, after the run in progress
                dropped.append(f"request {q['id']} ({q['op']}): {exc}")
            else:
                ids[req.id] = q["id"]
            schedule.popleft()
        link.advance(period)
        out = d.tick(0.0)
        pulses += out.command is not None and out.command.op == "pulse"
        r = d.last_result
        if r and r.get("request") in ids and ids[r["request"]] not in results:
            entry = {"op": r.get("op"), **_summary(r)}
            if r.get("op") == "align" and d.target_px is not None:
                truth = link.stage.truth().mark_center_px
                entry["true_error_nm"] = [float(v) for v in
                                          np.linalg.solve(a_true, np.asarray(d.target_px) - np.asarray(truth)) * 1e3]
            results[ids[r["request"]]] = entry
        if not schedule and d.mode in ("idle", "fault") and tick >= last_tick:
            break
    d.shutdown()
    return {"results": results, "pulses": pulses, "ticks": tick, "delayed": delayed, "dropped": dropped}


def resimulate_whatif(rec: Recording, work: _Workdir, raw: Mapping[str, Any],
                      overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The recorded schedule re-simulated with the recorded configuration and with the what-if."""
    _, _, source = _sim_config(rec.static)
    base = resimulate(rec, work.config(raw))
    work_b = _Workdir(rec.static)  # the what-if's own calibration copies: the first run may have rewritten them
    try:
        alt = resimulate(rec, work_b.config(raw, overrides))
    finally:
        work_b.close()
    recorded = {}
    for t in rec.ticks:
        r = t.get("last_result")
        if r and "request" in r:
            recorded[int(r["request"])] = {"op": r.get("op"), **_summary(r)}
    return {"mode": f"re-simulated from the recorded start on {source}, the recorded requests at their recorded ticks",
            "recorded": recorded, "baseline": base, "whatif": alt,
            "changes": config_changes(raw, json.loads(json.dumps(_asdict(work.config(raw, overrides)))))}


def _res_text(r: Mapping[str, Any] | None) -> str:
    if not r:
        return "-"
    s = "ok" if r.get("success") else f"failed ({r.get('reason', '')})"
    if "pulses" in r:
        s += f", {r['pulses']} pulses"
    if r.get("residual_nm") is not None:
        s += ", residual " + ", ".join(f"{v:+.1f}" if v is not None else "nan" for v in r["residual_nm"]) + " nm"
    if r.get("true_error_nm") is not None:
        s += ", TRUE " + ", ".join(f"{v:+.1f}" for v in r["true_error_nm"]) + " nm"
    return s


def whatif_lines(w: Mapping[str, Any]) -> list[str]:
    out = [f"what-if mode: {w['mode']}", "what-if settings: " + ("; ".join(w["changes"]) or "none")]
    base, alt = w["baseline"], w["whatif"]
    for rid in sorted(set(w["recorded"]) | set(base["results"]) | set(alt["results"])):
        op = (w["recorded"].get(rid) or base["results"].get(rid) or alt["results"].get(rid) or {}).get("op")
        out.append(f"  request {rid} ({op}): recorded {_res_text(w['recorded'].get(rid))} | re-simulated as recorded "
                   f"{_res_text(base['results'].get(rid))} | what-if {_res_text(alt['results'].get(rid))}")
    out.append(f"  pulses: re-simulated as recorded {base['pulses']}, what-if {alt['pulses']} "
               f"({alt['pulses'] - base['pulses']:+d}); ticks {base['ticks']} vs {alt['ticks']}")
    for note in alt["dropped"]:
        out.append(f"  what-if refused {note}")
    return out


def run_replay_cli(path: str, config_file: str | None = None, vision: bool = False, as_json: bool = False) -> int:
    """The ``nanoalign replay`` command: 0 when the replay matches (or the what-if ran), 1 on a divergence."""
    overrides = None
    if config_file:
        from daemon.io.config import read_toml

        overrides = read_toml(config_file)
    with contextlib.redirect_stdout(io.StringIO()):  # the replayed daemon's event lines
        report = replay_recording(path, overrides, vision=vision)
    if as_json:
        import dataclasses

        print(json.dumps(dataclasses.asdict(report), indent=2, default=str))
    else:
        for line in report.lines():
            print(line)
    return 0 if overrides or report.first is None else 1


__all__ = ["Divergence", "ReplayLink", "ReplayReport", "config_changes", "replay_recording", "resimulate",
           "run_replay_cli"]
