"""Reliability of a station, driven from outside as operators and intruders would; writes
docs/reliability.md.

Real processes on 127.0.0.1 (the stage process and the daemon, as the README starts them), real
Zenoh, the simulator's ground truth for the TRUE final error. Each case reports what was done,
what happened and the measured figure:

- faults injected and survived: daemon SIGKILL -> restart -> align first try; a second daemon;
  foreign commands; a 10x matrix; a frozen (SIGSTOPped) stage; stop under a storm of requests;
- requests fuzzed: random ops and bodies, every one must get a reply, none may change the state;
- load: many clients asking for the status at 20 Hz during alignments;
- soak: recording on, aligning now and then, the daemon's RSS and the recording's size over time.

    .venv/bin/python bench/reliability.py                       # ~6 min on 2 cores (soak 3 min)
    .venv/bin/python bench/reliability.py --soak-min 60 --fuzz 10000 --clients 50
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon import paper  # noqa: E402
from daemon.control import identify_characteristic_matrix  # noqa: E402
from daemon.errors import NanoalignError, ProtocolError  # noqa: E402
from daemon.io import messages as msg  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.ctl import DaemonClient  # noqa: E402
from daemon.io.keys import StationKeys  # noqa: E402
from daemon.io.processes import end_process, spawn_daemon, spawn_stage  # noqa: E402
from daemon.io.stage_client import StageClient, StageOwnedError  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402

A = np.asarray(paper.TABLE4_CASE_I)
CENTRE = np.array([383.5, 246.5])
STATION = "rel1"


def _matrix(scale: float = 1.0):
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    return identify_characteristic_matrix(moves, moves @ (A * scale).T)


class Station:
    """A stage process and a daemon on free loopback ports, an operator and an observer."""

    def __init__(self, work: Path, record: bool = False, matrix_scale: float = 1.0, seed: int = 1,
                 config: Path | None = None):
        self.work = work
        self.config = config
        work.mkdir(parents=True, exist_ok=True)
        save_characteristic_matrix(work / "nanoalign-matrix.json", _matrix(matrix_scale), {"station": STATION})
        self.sp, self.dp = free_port(), free_port()
        self.stage = spawn_stage(None, self.sp, station=STATION, seed=seed)
        self.daemon = None
        self.record = work / "run.rrd" if record else None
        self.observer_session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{self.sp}",)))
        self.observer = StageClient(self.observer_session, STATION, src="observer", subscribe_truth=True)
        self.observer.wait_alive(60.0)
        self.start_daemon()

    def start_daemon(self) -> None:
        self.daemon = spawn_daemon(self.config, self.sp, self.dp, station=STATION, record=self.record, cwd=self.work)
        self.session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{self.dp}",)))
        self.ctl = DaemonClient(self.session, STATION)
        self.ctl.wait_status(lambda s: s["stage_alive"] and s["target_px"] is not None, 60.0, "the daemon")

    def stop_daemon(self, sig: int = signal.SIGTERM) -> None:
        self.ctl.close()
        self.session.close()
        if sig == signal.SIGKILL:
            os.kill(self.daemon.pid, signal.SIGKILL)
            self.daemon.wait(10)
        end_process(self.daemon)

    def close(self) -> None:
        self.stop_daemon()
        self.observer.close()
        self.observer_session.close()
        end_process(self.stage)

    def true_error_nm(self, target) -> np.ndarray:
        truth = self.observer.wait_for(lambda c: c.truth.get("state"), 5.0, "the simulator's truth")
        return np.linalg.solve(A, np.asarray(target) - np.asarray(truth.mark_center_px)) * 1e3

    def align(self, offset_um=(0.3, -0.2), timeout_s: float = 60.0) -> dict:
        target = CENTRE + A @ np.asarray(offset_um)
        req = self.ctl.request("align", {"target_px": [float(target[0]), float(target[1])]})
        st = self.ctl.wait_result(req["request"], timeout_s)
        out = dict(st["last_result"], mode=st["mode"], fault=st["fault"])
        if st["mode"] == "idle":
            time.sleep(0.1)  # let a fresh truth arrive (bench only)
            out["true_error_nm"] = self.true_error_nm(target).tolist()
        return out

    def rss_mb(self) -> float:
        with open(f"/proc/{self.daemon.pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
        return float("nan")


def case_restart(work: Path) -> dict:
    s = Station(work / "restart")
    try:
        first = s.align()
        s.stop_daemon(signal.SIGKILL)
        t0 = time.monotonic()
        s.start_daemon()
        up_s = time.monotonic() - t0
        again = s.align((-0.2, 0.25))
        return {"case": "daemon SIGKILL -> restart -> align", "ok": first["success"] and again["success"],
                "detail": f"restarted and idle in {up_s:.1f} s; first align after restart: "
                          f"{again['pulses']} pulses, TRUE error {np.round(again['true_error_nm'], 1).tolist()} nm"}
    finally:
        s.close()


def case_second_daemon(work: Path) -> dict:
    s = Station(work / "second")
    try:
        other = spawn_daemon(None, s.sp, free_port(), station=STATION, cwd=s.work)
        code = other.wait(60)
        out = other.output.text()
        end_process(other)
        line = next((x for x in out.splitlines() if "error" in x), out[-200:])
        st = s.ctl.request("status")
        return {"case": "a second daemon on the same stage", "ok": code == 2 and "owned by" in out and st["mode"] == "idle",
                "detail": f"exit {code}: {line.strip()}"}
    finally:
        s.close()


def case_foreign(work: Path) -> dict:
    s = Station(work / "foreign")
    try:
        s.align()
        c0 = s.ctl.request("status")["counts"]
        intr_session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{s.sp}",)))
        intruder = StageClient(intr_session, STATION, src="nanoalign-daemon-" + STATION)  # even under its name
        refused = 0
        for _ in range(20):
            try:
                intruder.pulse(0.8, 0.8)
            except StageOwnedError:
                refused += 1
        # and raw commands in the owner's exact name (every state shows it), with a huge seq
        owner = intruder.wait_for(lambda c: c.state is not None and c.state.owner, 5.0, "the owner's name")
        forged = msg.encode_command(msg.StageCommand(seq=10**15, op="jog", vx=0.9, vy=0.9, ttl_s=5.0, src=owner))
        for _ in range(20):
            intr_session.put(StationKeys(STATION).stage_cmd, forged)
        time.sleep(0.5)
        st = s.ctl.request("status")
        after = s.align((0.1, 0.1))
        intruder.close()
        intr_session.close()
        return {"case": "foreign commands (client refused by the lease, forged raw commands)",
                "ok": st["counts"] == c0 and refused == 20 and after["success"],
                "detail": f"{refused}/20 client pulses refused ('owned by ...'), 20 jogs forged in the owner's name: counts "
                          f"{c0} -> {st['counts']}; the next align: {after['success']}"}
    finally:
        s.close()


def case_wrong_matrix(work: Path) -> dict:
    s = Station(work / "matrix10", matrix_scale=10.0)
    try:
        r = s.align((0.4, -0.3))
        return {"case": "a 10x matrix with a valid checksum", "ok": r["mode"] == "fault"
                and "calibration does not match" in r["fault"], "detail": f"mode {r['mode']}: {r['fault'][:140]}"}
    finally:
        s.close()


def case_frozen_stage(work: Path) -> dict:
    s = Station(work / "frozen")
    try:
        target = CENTRE + A @ np.array([3.0, -2.0])
        req = s.ctl.request("align", {"target_px": [float(target[0]), float(target[1])]})
        s.ctl.wait_status(lambda st: st["mode"] == "aligning", 10.0, "aligning")
        os.kill(s.stage.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        st = s.ctl.wait_result(req["request"], 30.0)
        fault_s = time.monotonic() - t0
        os.kill(s.stage.pid, signal.SIGCONT)
        s.ctl.wait_status(lambda x: x["stage_alive"], 30.0, "the stage back")
        s.ctl.request("reset")
        s.ctl.wait_mode(("idle",), 10.0, after_tick=s.ctl.request("status")["tick"])
        again = s.align((0.1, 0.1))
        return {"case": "frozen stage (SIGSTOP mid-alignment)", "ok": "not responding" in st["fault"] and again["success"],
                "detail": f"fault after {fault_s:.2f} s: {st['fault'][:110]}; after SIGCONT + reset the next align "
                          f"succeeded: {again['success']}"}
    finally:
        s.close()


def case_stop_storm(work: Path, n: int) -> dict:
    s = Station(work / "storm")
    try:
        target = CENTRE + A @ np.array([6.0, 4.0])
        req = s.ctl.request("align", {"target_px": [float(target[0]), float(target[1])]})
        s.ctl.wait_status(lambda st: st["mode"] == "aligning" and st["tick"] > 0, 10.0, "aligning")
        replies, errors = [], []

        def storm(k: int) -> None:
            for _ in range(k):
                try:
                    replies.append(s.ctl.request("reset", timeout_s=5.0))
                except NanoalignError as exc:
                    errors.append(str(exc))

        threads = [threading.Thread(target=storm, args=(n // 8,)) for _ in range(8)]
        for t in threads:
            t.start()
        ev0 = max((e.seq for e in list(s.observer.events)), default=0)
        t0 = time.monotonic()
        s.ctl.request("stop")
        s.observer.wait_event("stopped", 5.0, after_seq=ev0)
        stop_s = time.monotonic() - t0
        quanta = s.observer.state.pulses
        for t in threads:
            t.join()
        st = s.ctl.wait_result(req["request"], 10.0)
        seq = s.observer.state.seq
        s.observer.wait_for(lambda c: c.state.seq > seq + 10, 5.0, "newer states")
        after = s.observer.state.pulses
        lost = n // 8 * 8 - len(replies) - len(errors)
        return {"case": f"stop during an alignment under a storm of {n} requests",
                "ok": st["mode"] == "idle" and st["last_result"]["reason"] == "stopped by the operator" and lost == 0
                and after == quanta,
                "detail": f"the stage stopped {stop_s * 1e3:.0f} ms after the stop was sent, {after - quanta} pulse quanta "
                          f"after it; the alignment ended "
                          f"'{st['last_result']['reason']}'; {len(replies)} accepted, {len(errors)} refused "
                          f"({errors[0][:60] if errors else '-'}), {lost} without a reply"}
    finally:
        s.close()


def _fuzz_body(rng: random.Random) -> bytes:
    kind = rng.random()
    if kind < 0.2:
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64)))
    if kind < 0.3:
        return b"[" * rng.randint(100, 5000)
    if kind < 0.4:
        return ('{"target_px": [' + "9" * rng.randint(300, 6000) + ", 1]}").encode()

    def value(d: int):
        r = rng.random()
        if d > 3 or r < 0.3:
            return rng.choice([None, True, 1, -1, 2.5, 1e308, "x" * rng.randint(0, 50), float("nan")])
        if r < 0.6:
            return [value(d + 1) for _ in range(rng.randint(0, 4))]
        return {rng.choice(["target_px", "repetitions", "v", "op", "x" * 30]): value(d + 1) for _ in range(rng.randint(1, 3))}

    return json.dumps(value(0), allow_nan=True).encode()


def case_fuzz(work: Path, n: int, seed: int = 7) -> dict:
    s = Station(work / "fuzz")
    rng = random.Random(seed)
    ops = list(msg.REQUEST_OPS) + ["status", "fly", "ALIGN", "x" * 60]
    key = StationKeys(STATION)

    def snapshot():
        st = s.ctl.request("status")
        return (st["mode"], st["target_px"], st["counts"], json.dumps(st["last_result"]), st["matrix"])

    try:
        before = snapshot()
        sent = no_reply = ok_replies = skipped_valid = 0
        changed = []
        t0 = time.monotonic()
        while sent < n:
            op, body = rng.choice(ops), _fuzz_body(rng)
            if op in msg.REQUEST_OPS:
                try:
                    msg.parse_request(op, body, 1)
                    skipped_valid += 1  # a valid request would change the state on purpose: not fuzz
                    continue
                except ProtocolError:
                    pass
            if op == "status":
                body = b""
            replies = list(s.session.get(key.api(op), payload=body, timeout=5.0))
            sent += 1
            if not replies:
                no_reply += 1
            elif op == "status" and replies[0].ok is not None:
                ok_replies += 1
            if sent % 1000 == 0 and snapshot() != before:
                changed.append(sent)
        elapsed = time.monotonic() - t0
        crashed = s.daemon.poll() is not None
        after = snapshot()
        if after != before:
            changed.append(sent)
        return {"case": f"{n} fuzzed requests (random ops, bytes, deep nesting, huge numbers, NaN)",
                "ok": no_reply == 0 and not crashed and not changed,
                "detail": (f"{n} sent in {elapsed:.1f} s ({n / elapsed:.0f}/s), {no_reply} without a reply, "
                           f"{'no' if not changed else len(changed)} state changes, 0 crashes; {skipped_valid} generated "
                           f"bodies were valid requests and not sent") if not crashed else "the daemon crashed",
                "state_changes": changed, "no_reply": no_reply}
    finally:
        s.close()


def case_load(work: Path, clients: int, seconds: float) -> dict:
    s = Station(work / "load")
    stop = threading.Event()
    counts = {"sent": 0, "replied": 0, "lost": 0}
    lock = threading.Lock()

    def client() -> None:
        sess = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{s.dp}",)))
        key = StationKeys(STATION).api("status")
        nxt = time.monotonic()
        try:
            while not stop.is_set():
                r = list(sess.get(key, timeout=5.0))
                with lock:
                    counts["sent"] += 1
                    counts["replied" if r and r[0].ok is not None else "lost"] += 1
                nxt += 0.05
                time.sleep(max(0.0, nxt - time.monotonic()))
        finally:
            sess.close()

    threads = [threading.Thread(target=client) for _ in range(clients)]
    try:
        for t in threads:
            t.start()
        st0 = s.ctl.request("status")
        results = []
        t_end = time.monotonic() + seconds
        rng = np.random.default_rng(3)
        while time.monotonic() < t_end:
            results.append(s.align(rng.uniform(-0.5, 0.5, 2)))
        stop.set()
        for t in threads:
            t.join()
        st = s.ctl.request("status")
        ok = sum(r["success"] and np.all(np.abs(r["true_error_nm"]) <= 20) for r in results)
        return {"case": f"{clients} clients asking the status at 20 Hz during alignments ({seconds:.0f} s)",
                "ok": counts["lost"] == 0 and ok == len(results),
                "detail": f"{counts['sent']} requests, {counts['lost']} without a reply; {ok}/{len(results)} alignments "
                          f"TRUE within ±20 nm; loop lateness p50 {st['lateness_ms']['p50']:.2f} ms, p99 "
                          f"{st['lateness_ms']['p99']:.2f} ms; overruns {st['overruns'] - st0['overruns']}"}
    finally:
        stop.set()
        s.close()


SOAK_TOML = """[recording]
rotate_minutes = 5.0
keep_files = 6
"""


def _soak_trend(a: np.ndarray, period_s: float, warmup_s: float) -> dict:
    """RSS growth after the warm-up, three ways: end to end (the last sample against the first),
    and the lowest (floor) and highest (peak) RSS of the last full rotation period against the
    first: the recording's memory is a saw-tooth of one period, so the floor and the peak
    compare like with like."""
    w = a[a[:, 0] >= warmup_s]
    k = ((w[:, 0] - warmup_s) // period_s).astype(int)
    full = [i for i in range(k.max() + 1) if (k == i).sum() >= 0.8 * period_s / 10.0]
    first, last = (full[0], full[-1]) if full else (0, 0)
    lo = [w[k == i, 1].min() for i in (first, last)]
    hi = [w[k == i, 1].max() for i in (first, last)]
    def pct(b: float, e: float) -> float:
        return (e - b) / b * 100.0

    mins = (w[-1, 0] - w[0, 0]) / 60.0
    return {"start": w[0, 1], "end": w[-1, 1], "end_pct": pct(w[0, 1], w[-1, 1]), "floor": lo, "peak": hi,
            "floor_pct": pct(*lo), "peak_pct": pct(*hi), "periods": (first, last), "minutes": mins,
            "floor_mb_per_h": (lo[1] - lo[0]) / max((last - first) * period_s / 3600.0, 1e-9)}


def case_soak(work: Path, minutes: float, out: Path) -> dict:
    """Recording on (5-minute files, the newest 6 kept), an alignment every ~10 s, the daemon's
    RSS (and where it lives, daemon.io.memory.regions_mb) every 10 s."""
    from daemon.io.memory import regions_mb

    (work / "soak").mkdir(parents=True, exist_ok=True)
    (work / "soak" / "daemon.toml").write_text(SOAK_TOML)
    s = Station(work / "soak", record=True, config=work / "soak" / "daemon.toml")
    samples = []
    kinds = ("heap", "glibc_arenas", "rerun_alloc", "anon_other", "files")
    try:
        t0 = time.monotonic()
        rng = np.random.default_rng(5)
        n_align, faults = 0, []
        while time.monotonic() - t0 < minutes * 60:
            try:
                r = s.align(rng.uniform(-0.5, 0.5, 2))
                n_align += bool(r.get("success"))
                if r["mode"] == "fault":
                    raise NanoalignError(r["fault"])
            except NanoalignError as exc:  # a fault on a loaded machine: say it, reset, go on
                faults.append(str(exc)[:100])
                s.ctl.request("reset")
                s.ctl.wait_mode(("idle",), 30.0, after_tick=s.ctl.request("status")["tick"])
            wait_until = time.monotonic() + 10.0
            while time.monotonic() < wait_until:
                time.sleep(min(1.0, wait_until - time.monotonic()))
            files = list(s.work.glob("*.rrd"))
            reg = regions_mb(s.daemon.pid)
            samples.append((time.monotonic() - t0, s.rss_mb(), sum(p.stat().st_size for p in files) / 1e6,
                            len(files), *(reg.get(k, 0.0) for k in kinds)))
        a = np.asarray(samples)
        gcs = s.ctl.request("status").get("phases_ms", {}).get("gc", {})
        warmup_s = 300.0 if minutes >= 15 else a[-1, 0] / 3
        tr = _soak_trend(a, 300.0, warmup_s)
        np.savetxt(out / "reliability-soak.csv", a, delimiter=",", comments="", fmt="%.1f",
                   header="t_s,rss_mb,recording_mb,rrd_files," + ",".join(f"{k}_mb" for k in kinds))
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=(3, 2))
            ax.plot(a[:, 0] / 60, a[:, 1], label="daemon RSS (MB)")
            ax.axvline(warmup_s / 60, color="0.6", lw=0.8, ls=":")
            ax.set_ylabel("RSS (MB)")
            ax2 = ax.twinx()
            ax2.plot(a[:, 0] / 60, a[:, 2], color="tab:orange", label="recording on disk (MB)")
            ax2.set_ylabel("recording (MB)")
            fig.legend(loc="upper left", fontsize=8)
            for i, k in enumerate(kinds):
                bx.plot(a[:, 0] / 60, a[:, 4 + i], label=k)
            bx.set_ylabel("RSS by kind (MB)")
            bx.set_xlabel("minutes")
            bx.legend(fontsize=7, ncol=5, loc="upper left")
            fig.tight_layout()
            fig.savefig(out / "reliability-soak.png", dpi=100)
        except Exception as exc:  # the figures stand without the plot
            print("plot:", exc)
        ok = tr["floor_pct"] < 5.0 and tr["peak_pct"] < 5.0 and tr["end_pct"] < 5.0
        return {"case": f"soak, recording on, an alignment every ~10 s ({minutes:.0f} min)", "ok": ok,
                "detail": f"RSS after the {warmup_s / 60:.0f}-min warm-up {tr['start']:.0f} -> {tr['end']:.0f} MB "
                          f"({tr['end_pct']:+.1f} % in {tr['minutes']:.0f} min); floor of the 5-min periods "
                          f"{tr['floor'][0]:.0f} -> {tr['floor'][1]:.0f} MB ({tr['floor_pct']:+.1f} %, "
                          f"{tr['floor_mb_per_h']:+.1f} MB/h), peak {tr['peak'][0]:.0f} -> {tr['peak'][1]:.0f} MB "
                          f"({tr['peak_pct']:+.1f} %); recording {a[-1, 2]:.1f} MB on disk in {int(a[-1, 3])} files "
                          f"(max {int(a[:, 3].max())}); "
                          f"{n_align} alignments, {len(faults)} faults" + (f" (first: {faults[0]})" if faults else "")
                          + f"; malloc_trim {gcs.get('malloc_trims', 0)} times, at most "
                            f"{gcs.get('malloc_trim_max_ms', 0.0):.1f} ms"}
    finally:
        s.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fuzz", type=int, default=10000)
    p.add_argument("--storm", type=int, default=1000)
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--load-s", type=float, default=30.0)
    p.add_argument("--soak-min", type=float, default=3.0)
    p.add_argument("--only", help="comma-separated case names (restart,second,foreign,matrix,frozen,storm,fuzz,load,soak)")
    p.add_argument("--write-docs", action="store_true", help="write docs/reliability.md")
    p.add_argument("--station", default=STATION, help="station name (unique on a shared machine)")
    p.add_argument("--soak-out", type=Path, default=Path(__file__).resolve().parents[1] / "docs",
                   help="where the soak writes reliability-soak.csv and .png")
    args = p.parse_args()
    globals()["STATION"] = args.station
    work = Path(tempfile.mkdtemp(prefix="nanoalign-reliability-"))
    out = Path(__file__).resolve().parents[1] / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    cases = {
        "restart": lambda: case_restart(work), "second": lambda: case_second_daemon(work),
        "foreign": lambda: case_foreign(work), "matrix": lambda: case_wrong_matrix(work),
        "frozen": lambda: case_frozen_stage(work), "storm": lambda: case_stop_storm(work, args.storm),
        "fuzz": lambda: case_fuzz(work, args.fuzz), "load": lambda: case_load(work, args.clients, args.load_s),
        "soak": lambda: case_soak(work, args.soak_min, args.soak_out),
    }
    chosen = args.only.split(",") if args.only else list(cases)
    rows = []
    load0 = os.getloadavg()[0]
    for name in chosen:
        t0 = time.monotonic()
        try:
            r = cases[name]()
        except Exception as exc:
            r = {"case": name, "ok": False, "detail": f"the case itself failed: {type(exc).__name__}: {exc}"}
        r["s"] = time.monotonic() - t0
        rows.append(r)
        print(f"{'PASS' if r['ok'] else 'FAIL'}  {r['case']}: {r['detail']}  ({r['s']:.0f} s)", flush=True)
    print(f"load average at start {load0:.1f}, at end {os.getloadavg()[0]:.1f} (2 cores)")
    if args.write_docs:
        write_docs(rows, args, load0)
    return 0 if all(r["ok"] for r in rows) else 1


def write_docs(rows, args, load0) -> None:
    path = Path(__file__).resolve().parents[1] / "docs" / "reliability.md"
    lines = ["# Reliability", "",
             "Measured by driving real processes from outside, as operators and intruders would "
             "(`bench/reliability.py`; the fast cases are also tests in `tests/`).", "", "```",
             f".venv/bin/python bench/reliability.py --fuzz {args.fuzz} --storm {args.storm} --clients {args.clients} "
             f"--load-s {args.load_s:.0f} --soak-min {args.soak_min:.0f} --write-docs", "```", "",
             f"On {time.strftime('%Y-%m-%d')}, this 2-core VM (load average {load0:.1f} at the start, shared with other work).",
             "", "| case | result | what happened |", "| --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['case']} | {'pass' if r['ok'] else '**FAIL**'} | {r['detail']} |")
    # the soak's section (written by hand from the long runs) is kept as it is
    old = path.read_text() if path.exists() else ""
    kept = old[old.index("## Soak"):] if "## Soak" in old else (
        "## Soak\n\n`docs/reliability-soak.csv` (t_s, rss_mb, recording_mb, ...) and `docs/reliability-soak.png`.\n")
    path.write_text("\n".join(lines) + "\n\n" + kept)


if __name__ == "__main__":
    raise SystemExit(main())
