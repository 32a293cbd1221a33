"""``nanoalign conformance``: every rule of docs/protocol.md, checked against a running stage process.

The suite is a client of the stage like any other: it claims the lease, sends commands and
malformed payloads, watches states and events, and opens a second session to play a second
sender (an intruder, then an owner whose session dies). Each rule gives pass/fail with what was
measured; timed rules are repeated (``--repeat``) and reported as medians and maxima.

It moves the stage only a little: jogs and pulses at ±``JOG_V`` on the x axis (alternating in
sign, so the net travel stays near zero), and pulses at 0 V (which occupy the output without
moving) for the queue and time-to-live rules. It never homes. On the paper's motors ±0.3 V moves
about 0.04 µm per 10 ms quantum, so the whole suite travels a few µm. It says so before moving.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from daemon.errors import NanoalignError, StageError
from daemon.io import messages as msg
from daemon.io.config import ZenohConfig
from daemon.io.stage_client import StageClient, StageOwnedError
from daemon.io.zenoh_session import open_session

JOG_V = 0.3  # small: ~0.04 µm per quantum on the paper's x motor
ZERO = (0.0, 0.0)


@dataclass
class RuleResult:
    rule: str
    passed: bool
    measured: str = ""
    detail: str = ""
    figures: dict[str, Any] = field(default_factory=dict)


def _median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


class Conformance:
    """Run the rules with an owner client (``owner``) on ``session``; ``connect`` for second sessions."""

    def __init__(self, session: zenoh.Session, station: str, zenoh_cfg: ZenohConfig, repeat: int = 5,
                 log: Callable[[str], None] = print):
        self.session, self.station, self.zcfg = session, station, zenoh_cfg
        self.repeat = max(1, repeat)
        self.log = log
        self.c = StageClient(session, station, src="conformance", subscribe_frames=False)
        self._raw = session.declare_publisher(self.c.keys.stage_cmd)
        self.results: list[RuleResult] = []
        self.info: dict[str, Any] = {}
        self._jog_sign = 1.0

    # ------------------------------------------------------------------ helpers
    def _put(self, payload: bytes | dict[str, Any]) -> None:
        self._raw.put(payload if isinstance(payload, bytes) else json.dumps(payload).encode())

    def _cmd(self, seq: int, op: str, **kw: Any) -> bytes:
        return msg.encode_command(self.c.sign(msg.StageCommand(seq=seq, op=op, stamp_ns=time.time_ns(),
                                                               src=self.c.src, **kw)))

    def _event_after(self, seq0: int, pred: Callable[[msg.StageEvent], bool], timeout_s: float = 2.0,
                     what: str = "an event") -> msg.StageEvent:
        return self.c.wait_for(lambda c: next((e for e in list(c.events) if e.seq > seq0 and pred(e)), None),
                               timeout_s, what)

    def _last_event_seq(self) -> int:
        ev = list(self.c.events)
        return ev[-1].seq if ev else 0

    def _state_after(self, t_ns: int, pred: Callable[[msg.StageState], bool] = lambda s: True,
                     timeout_s: float = 2.0, what: str = "a state") -> msg.StageState:
        return self.c.wait_for(lambda c: c.state if c.state is not None and c.state.stamp_ns > t_ns
                               and pred(c.state) else None, timeout_s, what)

    def _quiet(self, quanta: int = 5) -> msg.StageState:
        """Wait for 0 V and a few states: nothing of the previous rule still runs."""
        st = self.c.wait_for(lambda c: c.state if c.state and c.state.output_v == ZERO else None, 3.0, "0 V")
        return self._state_after(st.stamp_ns + int(quanta * self.quantum_s * 1e9), timeout_s=3.0)

    def _jog_v(self) -> float:
        self._jog_sign = -self._jog_sign
        return JOG_V * self._jog_sign

    def _second_session(self) -> zenoh.Session:
        return open_session(ZenohConfig(mode=self.zcfg.mode, listen=(), connect=self.zcfg.connect,
                                        config_file=self.zcfg.config_file))

    def record(self, r: RuleResult) -> RuleResult:
        self.results.append(r)
        self.log(f"  {'PASS' if r.passed else 'FAIL'}  {r.rule}: {r.measured}" + (f" ({r.detail})" if r.detail else ""))
        return r

    def check(self, name: str, fn: Callable[[], RuleResult]) -> None:
        try:
            self.record(fn())
        except (NanoalignError, AssertionError) as exc:
            self.record(RuleResult(name, False, "", f"{type(exc).__name__}: {exc}"))
        finally:
            try:  # whatever happened, nothing keeps moving
                self.c.stop()
            except Exception:
                pass

    # ------------------------------------------------------------------ rules
    def rule_liveliness(self) -> RuleResult:
        t0 = time.monotonic()
        self.c.wait_alive(timeout_s=10.0)
        up_s = time.monotonic() - t0
        self.info = self.c.query_info()
        missing = [k for k in ("kind", "um_per_count", "axes", "camera") if k not in self.info]
        self.quantum_s = float(self.info.get("pulse_on_s", 0.01))
        self.max_pending = int(self.info.get("max_pending", 16))
        rate = float(self.info.get("state_rate_hz", 100.0))
        first = self.c.wait_for(lambda c: c.state, 2.0, "a state")
        time.sleep(0)  # (no sleep: the next wait is on states)
        last = self._state_after(first.stamp_ns + 1_000_000_000, timeout_s=3.0, what="a second of states")
        hz = (last.seq - first.seq) / ((last.stamp_ns - first.stamp_ns) * 1e-9)
        ok = not missing and self.c.alive and hz >= 0.8 * rate
        return RuleResult("liveliness, info and state rate", ok,
                          f"token seen, info answered ({self.info.get('kind')}), {hz:.0f} states/s (stated {rate:.0f})",
                          f"missing info fields {missing}" if missing else "",
                          {"state_hz": hz, "alive_wait_s": up_s})

    def rule_validation(self) -> RuleResult:
        base = self._quiet()
        bad: list[tuple[str, bytes]] = [
            ("not JSON", b"{nope"),
            ("wrong version", json.dumps({"v": 999, "type": "cmd", "seq": 1, "op": "pulse", "src": self.c.src}).encode()),
            ("missing seq", json.dumps({"v": msg.PROTOCOL_VERSION, "type": "cmd", "op": "pulse", "vx": 0.3,
                                        "src": self.c.src}).encode()),
            ("extra field", json.dumps({"v": msg.PROTOCOL_VERSION, "type": "cmd", "seq": 10**6, "op": "pulse",
                                        "warp": 9, "src": self.c.src}).encode()),
            ("NaN voltage", (f'{{"v":{msg.PROTOCOL_VERSION},"type":"cmd","seq":1000001,"op":"jog","vx":NaN,'
                             f'"src":"{self.c.src}"}}').encode()),
            ("voltage 1.5", json.dumps({"v": msg.PROTOCOL_VERSION, "type": "cmd", "seq": 1000002, "op": "jog",
                                        "vx": 1.5, "ttl_s": 1.0, "src": self.c.src}).encode()),
            ("on-time too long", json.dumps({"v": msg.PROTOCOL_VERSION, "type": "cmd", "seq": 1000003, "op": "pulse",
                                             "vx": 0.3, "on_s": float(self.info.get("max_on_s", 1.0)) + 1.0,
                                             "src": self.c.src}).encode()),
            ("unknown op", json.dumps({"v": msg.PROTOCOL_VERSION, "type": "cmd", "seq": 1000004, "op": "fly",
                                       "src": self.c.src}).encode()),
        ]
        refused = []
        e0 = self._last_event_seq()
        for name, payload in bad:
            self._put(payload)
            ev = self._event_after(e0, lambda e: e.kind == "rejected" and e.reason == "malformed", 2.0,
                                   f"rejected for {name}")
            e0 = ev.seq
            refused.append(name)
        after = self._quiet()
        still = after.pulses == base.pulses and after.counts == base.counts and after.output_v == ZERO
        # the malformed seqs must not have moved the owner's order: a normal command still works
        seq = self.c.pulse(0.0, 0.0)
        self.c.wait_done(seq, 2.0)
        return RuleResult("malformed commands refused, no motion", still and len(refused) == len(bad),
                          f"{len(refused)}/{len(bad)} rejected (reason malformed); pulses {base.pulses}->{after.pulses}",
                          ", ".join(refused))

    def rule_confirmation(self) -> RuleResult:
        lat = []
        st0 = self._quiet()
        for i in range(self.repeat * 2):
            v = JOG_V if i % 2 == 0 else -JOG_V
            t = time.monotonic()
            seq = self.c.pulse(v, 0.0)
            st = self.c.wait_done(seq, 2.0)
            lat.append(time.monotonic() - t)
            assert st.cmd_seq >= seq and st.output_v == ZERO
        st1 = self.c.state
        return RuleResult("state confirms each command (cmd_seq, 0 V)", st1.pulses - st0.pulses == 2 * self.repeat,
                          f"{2 * self.repeat} pulses, confirmed after median {_median(lat) * 1e3:.1f} ms, "
                          f"max {max(lat) * 1e3:.1f} ms", f"net travel {st1.counts[0] - st0.counts[0]} counts",
                          {"confirm_median_s": _median(lat), "confirm_max_s": max(lat)})

    def rule_order(self) -> RuleResult:
        self._quiet()
        base = self.c.state
        s = self.c._seq + 10
        self.c._seq = s + 10
        e0 = self._last_event_seq()
        self._put(self._cmd(s + 5, "pulse"))  # 0 V pulse, accepted
        self._put(self._cmd(s + 2, "pulse", vx=JOG_V))  # older: stale
        self._put(self._cmd(s + 5, "pulse", vx=JOG_V))  # repeated: stale
        ev1 = self._event_after(e0, lambda e: e.kind == "stale" and e.cmd_seq == s + 2, 2.0, "stale for an older seq")
        ev2 = self._event_after(e0, lambda e: e.kind == "stale" and e.cmd_seq == s + 5, 2.0, "stale for a repeated seq")
        # (not wait_done: the repeated seq's stale event names the same seq as the accepted one)
        st = self.c.wait_for(lambda c: c.state if c.state.cmd_seq >= s + 5 and c.state.output_v == ZERO else None,
                             2.0, f"command {s + 5} to finish")
        after = self._quiet()
        ok = after.pulses == base.pulses + 1 and ev1.reason == "stale" and ev2.reason == "stale"
        return RuleResult("order: old or repeated seq is stale", ok,
                          f"seq {s + 2} and repeated {s + 5} stale; only {after.pulses - base.pulses} pulse ran",
                          "" if st.counts == base.counts else "the 0 V pulse moved the stage?")

    def rule_ttl(self) -> RuleResult:
        self._quiet()
        base = self.c.state
        e0 = self._last_event_seq()
        a = self.c.pulse(0.0, 0.0, ttl_s=1e-6)  # cannot start within 1 µs of receipt
        self._event_after(e0, lambda e: e.kind == "expired" and e.cmd_seq == a, 2.0, "expired (1 µs ttl)")
        # a pulse queued behind a 0 V pulse of 0.3 s, with a ttl of 0.05 s, cannot start in time
        hold = self.c.pulse(0.0, 0.0, on_s=0.3, ttl_s=1.0)
        t = time.monotonic()
        b = self.c.pulse(JOG_V, 0.0, ttl_s=0.05)
        ev_b = self._event_after(e0, lambda e: e.kind == "expired" and e.cmd_seq == b, 2.0, "expired behind a pulse")
        waited = time.monotonic() - t
        self.c.wait_done(hold, 2.0)
        after = self._quiet()
        ran = after.pulses - base.pulses
        q = round(0.3 / self.quantum_s)
        ok = ran == q and after.counts == base.counts and self.c.dropped(b) is not None
        return RuleResult("a pulse not started within its ttl expires unexecuted", ok,
                          f"1 µs ttl expired; 50 ms ttl behind a 300 ms pulse expired after {waited * 1e3:.0f} ms; "
                          f"{ran} quanta ran (the 0 V hold: {q})", ev_b.message, {"expired_after_s": waited})

    def rule_queue(self) -> RuleResult:
        self._quiet()
        base = self.c.state
        e0 = self._last_event_seq()
        hold = self.c.pulse(0.0, 0.0, on_s=0.5, ttl_s=1.0)
        self.c.wait_for(lambda c: c.state.cmd_seq >= hold, 2.0, "the hold pulse to start")
        queued = [self.c.pulse(JOG_V, 0.0, ttl_s=5.0) for _ in range(self.max_pending)]
        over = self.c.pulse(JOG_V, 0.0, ttl_s=5.0)
        ev = self._event_after(e0, lambda e: e.kind == "rejected" and e.cmd_seq == over, 2.0, "queue full")
        t = time.monotonic()
        stop = self.c.stop()
        self._event_after(e0, lambda e: e.kind == "stopped" and e.cmd_seq == stop, 2.0, "stopped")
        cancelled = [self._event_after(e0, lambda e, q=q: e.kind == "cancelled" and e.cmd_seq == q, 2.0,
                                       f"cancelled {q}") for q in queued]
        zero = self.c.wait_for(lambda c: c.state if c.state.cmd_seq >= stop and c.state.output_v == ZERO else None,
                               2.0, "0 V after stop")
        dt = time.monotonic() - t
        after = self._quiet(10)
        ok = (ev.reason == "queue full" and len(cancelled) == self.max_pending
              and after.counts == base.counts and after.pulses == zero.pulses)
        return RuleResult("queue limit; stop clears the queue", ok,
                          f"{self.max_pending} queued, the next rejected (queue full); stop cancelled "
                          f"{len(cancelled)}, state at 0 V {dt * 1e3:.1f} ms after it", "none of the queue ran"
                          if after.counts == base.counts else "queued pulses moved the stage",
                          {"stop_to_zero_s": dt})

    def rule_stop(self) -> RuleResult:
        times = []
        other = self._second_session()
        try:
            stranger = StageClient(other, self.station, src="conformance-stranger", subscribe_frames=False,
                                   auto_claim=False)
            stranger.wait_alive(5.0)
            for i in range(self.repeat):
                v = self._jog_v()
                self.c.send("jog", v, 0.0, ttl_s=1.0)
                self.c.wait_for(lambda c: c.state.output_v == (v, 0.0), 2.0, "jog output")
                t = time.monotonic()
                sender = stranger if i % 2 else self.c  # stop from anyone is obeyed
                sender.stop()
                self.c.wait_for(lambda c: c.state.output_v == ZERO, 2.0, "0 V after stop")
                times.append(time.monotonic() - t)
            stranger.close()
        finally:
            other.close()
        ok = max(times) < 0.1
        return RuleResult("stop always wins (from the owner and from anyone)", ok,
                          f"jog -> 0 V in median {_median(times) * 1e3:.1f} ms, max {max(times) * 1e3:.1f} ms "
                          f"({self.repeat} stops)", "", {"stop_median_s": _median(times), "stop_max_s": max(times)})

    def _deadman_after(self, e0: int) -> msg.StageEvent | None:
        return next((e for e in list(self.c.events) if e.seq > e0 and e.kind == "deadman"), None)

    def _tick_overruns(self) -> int | None:
        """The stage's count of output ticks that woke more than a quantum late (its info), if it says."""
        try:
            n = self.c.query_info().get("output_tick", {}).get("overruns")
        except StageError:
            return None
        return int(n) if isinstance(n, (int, float)) else None

    def _refreshed_jog(self, v: float, ttl: float) -> tuple[int, int] | None:
        """Jog at v, refreshed 4 times every ~3 quanta; the last seq and the event seq before it,
        or None when the run says nothing about the stage (a loaded machine: retry): this client
        was too late with a refresh, or a refresh reached the stage too late (the dead-man's
        ``held_s``, on the stage's clock, is the full ttl: the stage did what the rule says). A
        dead-man before the ttl, or 0 V without one, is the stage's failure."""
        e0 = self._last_event_seq()
        seq = self.c.send("jog", v, 0.0, ttl_s=ttl)
        sent = time.monotonic()
        self.c.wait_for(lambda c: c.state.output_v == (v, 0.0) or self._deadman_after(e0), 2.0, "jog output")
        for _ in range(4):  # refreshed every ~3 quanta: it keeps going, no dead-man
            n = self.c.state.pulses
            try:
                self.c.wait_for(lambda c: c.state.pulses >= n + 3 or c.state.output_v == ZERO
                                or self._deadman_after(e0), 2.0, "jog progress")
            except StageError:
                pass
            late = time.monotonic() - sent > 0.8 * ttl
            if self._deadman_after(e0) is not None or self.c.state.output_v == ZERO:
                if late:
                    return None
                try:  # the state at 0 V may arrive before its event
                    ev = self._event_after(e0, lambda e: e.kind == "deadman", 2.0, "the dead-man event")
                except StageError:
                    raise AssertionError("the output went to 0 V during a refreshed jog without a dead-man "
                                         "event") from None
                if ev.held_s >= ttl:
                    return None
                raise AssertionError(f"dead-man after {ev.held_s * 1e3:.0f} ms (stage clock), before the ttl of "
                                     f"{ttl * 1e3:.0f} ms, while refreshed every ~{3 * self.quantum_s * 1e3:.0f} ms")
            seq = self.c.send("jog", v, 0.0, ttl_s=ttl)
            sent = time.monotonic()
        return seq, e0

    def rule_deadman_jog(self) -> RuleResult:
        ttl = 0.1
        limit = ttl + 3 * self.quantum_s
        held, seen = [], []
        retries = tick_late = 0
        while len(held) < self.repeat:
            overruns = self._tick_overruns()
            got = self._refreshed_jog(self._jog_v(), ttl)
            if got is None:
                retries += 1
                assert retries <= 3 * self.repeat, ("no run without a late refresh: this client refreshed late, "
                                                    "or its refreshes reached the stage after the ttl (machine "
                                                    "overloaded, or the stage does not take refreshes)")
                self._quiet()
                continue
            seq, e0 = got
            t = time.monotonic()
            self.c.wait_for(lambda c: c.state.output_v == ZERO, 2.0, "0 V after the last refresh")
            seen_s = time.monotonic() - t
            ev = self._event_after(e0, lambda e: e.kind == "deadman" and e.cmd_seq == seq, 2.0, "deadman")
            if (ev.held_s > limit or seen_s > ttl + 0.1) and overruns is not None \
                    and (self._tick_overruns() or 0) > overruns:
                # the stage's own output tick woke more than a quantum late during this run: the
                # machine was overloaded, the measurement says nothing about the rule
                tick_late += 1
                assert tick_late <= 3 * self.repeat, "the stage's output tick ran late in every run (machine overloaded)"
                self._quiet()
                continue
            seen.append(seen_s)
            held.append(ev.held_s)
        ok = min(held) >= ttl and max(held) <= limit and max(seen) <= ttl + 0.1
        repeated = [f"{retries} runs repeated: a refresh was late" if retries else "",
                    f"{tick_late} runs repeated: the stage's output tick ran late" if tick_late else ""]
        return RuleResult("dead-man: an unrefreshed jog goes to 0 V", ok,
                          f"ttl {ttl * 1e3:.0f} ms: held median {_median(held) * 1e3:.1f} ms (max "
                          f"{max(held) * 1e3:.1f}, stage clock); 0 V seen {_median(seen) * 1e3:.1f} ms after the "
                          f"last refresh (max {max(seen) * 1e3:.1f})",
                          "; ".join([f"stated: >= ttl and <= ttl + 3 quanta ({limit * 1e3:.0f} ms)", *filter(None, repeated)]),
                          {"held_median_s": _median(held), "held_max_s": max(held), "seen_median_s": _median(seen),
                           "seen_max_s": max(seen), "late_refresh_retries": retries, "late_tick_retries": tick_late})

    def rule_ownership(self) -> RuleResult:
        self.c.claim()
        self._quiet()
        base = self.c.state
        other = self._second_session()
        try:
            intruder = StageClient(other, self.station, src="conformance-intruder", subscribe_frames=False,
                                   auto_claim=False)
            intruder.wait_alive(5.0)
            e0 = self._last_event_seq()
            seq = intruder.pulse(JOG_V, 0.0)
            ev = self._event_after(e0, lambda e: e.kind == "rejected" and e.src == intruder.src and e.cmd_seq == seq,
                                   2.0, "rejected for the intruder")
            try:
                intruder.claim()
                refused = ""
            except StageOwnedError as exc:
                refused = str(exc)
            seen = intruder.wait_for(lambda c: c.dropped(seq), 2.0, "the intruder to see its refusal")
            # a forger in the owner's exact name (every state shows it), unsigned, with a huge seq
            e0 = self._last_event_seq()
            forged = 10**15
            other.put(self.c.keys.stage_cmd, msg.encode_command(msg.StageCommand(
                seq=forged, op="jog", vx=JOG_V, ttl_s=1.0, stamp_ns=time.time_ns(), src=self.c.src)))
            fev = self._event_after(e0, lambda e: e.cmd_seq == forged, 2.0, "the forged command's refusal")
            intruder.close()
        finally:
            other.close()
        after = self._quiet()
        # the owner is not locked out by the forged seq: its next command runs
        done = self.c.wait_done(self.c.pulse(0.0, 0.0), 2.0)
        ok = (ev.reason == "not the owner" and bool(refused) and self.c.src in refused
              and after.pulses == base.pulses and seen.reason == "not the owner"
              and fev.reason == "not the owner" and done.owner == self.c.src)
        return RuleResult("ownership: motion only from the owner, signed", ok,
                          f"intruder's pulse rejected (not the owner); its claim refused: {refused!r}; a jog "
                          f"forged in the owner's name with seq 10^15 refused ({fev.reason}), the owner's next "
                          f"command ran",
                          "" if after.pulses == base.pulses else "the intruder's pulse ran")

    def rule_lease_loss(self) -> RuleResult:
        times, handover = [], []
        for _ in range(self.repeat):
            self.c.release()  # hand the stage to another sender, which then dies
            self.c.wait_for(lambda c: c.state.owner == "", 2.0, "our lease released")
            other = self._second_session()
            try:
                owner = StageClient(other, self.station, src="conformance-owner", subscribe_frames=False)
                owner.wait_alive(5.0)
                owner.claim()
                v = self._jog_v()
                owner.send("jog", v, 0.0, ttl_s=5.0)  # a long ttl: only the lease can stop it
                self.c.wait_for(lambda c: c.state.output_v == (v, 0.0) and c.state.owner == owner.src, 2.0,
                                "the second owner's jog")
            except BaseException:
                other.close()
                raise
            t = time.monotonic()
            other.close()  # the session ends: its owner token goes
            self.c.wait_for(lambda c: c.state if c.state.output_v == ZERO else None, 2.0, "0 V on lease loss")
            times.append(time.monotonic() - t)
            self.c.wait_for(lambda c: c.state.owner == "", 2.0, "the lease released")
            t = time.monotonic()
            self.c.claim()  # a new owner may claim at once
            handover.append(time.monotonic() - t)
        ok = max(times) < 0.5
        return RuleResult("lease: the owner's session gone -> 0 V, a new owner may claim", ok,
                          f"0 V {_median(times) * 1e3:.1f} ms (median, max {max(times) * 1e3:.1f}) after the "
                          f"owner's session closed; re-claim in {_median(handover) * 1e3:.1f} ms", "jog ttl 5 s",
                          {"lease_zero_median_s": _median(times), "lease_zero_max_s": max(times),
                           "claim_median_s": _median(handover)})

    # ------------------------------------------------------------------ all
    def run(self) -> list[RuleResult]:
        self.quantum_s, self.max_pending = 0.01, 16
        self.check("liveliness, info and state rate", self.rule_liveliness)
        if not self.results[-1].passed:
            return self.results
        try:
            self.c.claim()
        except StageError as exc:
            self.record(RuleResult("claim the stage", False, "", str(exc)))
            return self.results
        start = self.c.state.counts
        for name, fn in (("ownership", self.rule_ownership),
                         ("malformed commands refused", self.rule_validation),
                         ("state confirms each command", self.rule_confirmation),
                         ("order and stale", self.rule_order),
                         ("time-to-live", self.rule_ttl),
                         ("queue limit and stop", self.rule_queue),
                         ("stop always wins", self.rule_stop),
                         ("dead-man (jog)", self.rule_deadman_jog),
                         ("dead-man (lease)", self.rule_lease_loss)):
            self.check(name, fn)
        end = self.c.state.counts
        self.travel_counts = (end[0] - start[0], end[1] - start[1])
        return self.results

    def close(self) -> None:
        try:
            self.c.stop()
        finally:
            self._raw.undeclare()
            self.c.close()


def table(results: list[RuleResult]) -> str:
    w = max(len(r.rule) for r in results)
    lines = [f"{'rule':<{w}}  result  measured", f"{'-' * w}  ------  --------"]
    for r in results:
        lines.append(f"{r.rule:<{w}}  {'pass' if r.passed else 'FAIL':<6}  {r.measured}"
                     + (f"  [{r.detail}]" if r.detail else ""))
    return "\n".join(lines)


def run_conformance_cli(args: Any) -> int:
    zcfg = ZenohConfig(listen=(), connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]),
                       config_file=str(args.zenoh_config or ""))
    print(f"nanoalign conformance: station {args.station!r} at {list(zcfg.connect)}.\n"
          f"  This suite MOVES THE STAGE a little: jogs and pulses at ±{JOG_V} V on x (alternating sign) and "
          f"0 V pulses;\n  on the paper's motors a few µm in all. It never homes. Ctrl-C stops it (and the stage).",
          flush=True)
    if not args.yes:
        if not sys.stdin.isatty():
            print("nanoalign conformance: not a terminal: pass --yes to allow the moves", file=sys.stderr)
            return 2
        if input("  Type 'yes' to proceed: ").strip().lower() != "yes":
            return 2
    session = open_session(zcfg)
    suite = Conformance(session, args.station, zcfg, repeat=args.repeat)
    try:
        results = suite.run()
    except KeyboardInterrupt:
        print("nanoalign conformance: interrupted, stage stopped", flush=True)
        return 130
    finally:
        suite.close()
        session.close()
    print()
    print(table(results))
    travel = getattr(suite, "travel_counts", None)
    passed = sum(r.passed for r in results)
    print(f"\n{passed}/{len(results)} rules pass" + (f"; net travel {travel} counts" if travel else ""), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"station": args.station, "info": suite.info, "travel_counts": travel,
                                         "results": [r.__dict__ for r in results]}, indent=2, default=str))
    return 0 if results and all(r.passed for r in results) else 1
