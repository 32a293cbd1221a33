"""Real-time settings of the loop thread, the garbage collector kept out of the tick, and the
time budget of each phase of a tick.

``RealtimeConfig`` is the ``[realtime]`` section (docs/realtime.md). ``apply_realtime`` is
called once from the loop's own thread before the first tick: scheduling policy and priority
(``SCHED_FIFO``/``SCHED_RR`` via ``os.sched_setscheduler``; the call applies to the calling
thread only), CPU affinity, ``mlockall`` (ctypes on libc), a 1 ns timer slack, ``gc.freeze()``
of everything allocated at start-up and ``gc.disable()``. What the operating system refuses is
not an error: the loop runs with normal scheduling and ``apply_realtime`` returns the lines that
say so (the daemon publishes each once as an event).

``Slack`` runs after a tick, before the loop sleeps: a young-generation collection when one is
due and the next deadline is far enough, timed; and, every few seconds, threads other than the
loop that inherited its real-time policy (a thread inherits the policy of the thread that starts
it: a calibration save, a dp solve) are put back to normal scheduling, so that nothing but the
loop runs above the competing processes' priority.

``PhaseBudget`` keeps the last ``window`` durations of each phase (read, sense, decide, act,
record) and reports p50 / p99 / max and how many went over their budget: the status and the
tick record say which phase ate a deadline.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import math
import os
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from daemon.errors import ConfigError
from daemon.schema import check_rules, rule

PHASES = ("read", "sense", "decide", "act", "record")
KEYS = (*PHASES, "lateness")  # what PhaseBudget keeps: the phases and the wake-up's lateness
POLICIES = ("other", "fifo", "rr")
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
PR_SET_TIMERSLACK = 29


@dataclass(frozen=True)
class RealtimeConfig:
    """The ``[realtime]`` section: how the loop defends its deadlines and how little it works."""

    #: scheduling of the loop thread: "other" (normal), "fifo" or "rr" (real-time; needs root,
    #: CAP_SYS_NICE or LimitRTPRIO=; refused -> normal scheduling, said once)
    policy: str = rule("other", choices=POLICIES)
    #: real-time priority of the loop thread (1..99; ros2_control uses 50)
    priority: int = rule(50, min=1, max=99)
    #: nice value of the process' other threads (Zenoh's, the recorder's; -20..19; 0: leave
    #: them): below the loop's real-time priority, above a competing normal process, so that a
    #: thread holding Python's interpreter lock when the loop wakes is not kept off the CPU
    others_nice: int = rule(0, min=-20, max=19)
    #: real-time priority of the other threads (0: normal scheduling). Below the loop's, so the
    #: loop preempts them; above every normal process, so a thread holding the interpreter
    #: lock is never kept off the CPU by one (it gives the lock up within switch_interval_s)
    others_priority: int = rule(0, min=0, max=98)
    #: OpenCV's worker threads (cv2.setNumThreads; 0: leave OpenCV's default). 1 keeps vision
    #: in the loop's own thread: a worker is a normal thread a competing process can keep off
    #: the CPU while the real-time loop waits for it
    vision_threads: int = rule(1, min=0, max=256)
    #: CPUs the loop thread may run on (empty: all)
    cpus: tuple[int, ...] = rule((), min=0, max=1023)
    #: mlockall(MCL_CURRENT | MCL_FUTURE): no page fault in a tick (needs LimitMEMLOCK=)
    lock_memory: bool = False
    #: gc.freeze() the start-up heap and gc.disable(); young collections run in the slack
    gc_in_slack: bool = True
    #: a young collection waits for this much slack before the next deadline (ms)
    gc_min_slack_ms: float = rule(5.0, min=0.0, max=1000.0)
    #: put threads that inherited the loop's real-time policy back to normal every n ticks (0: never)
    demote_every: int = rule(100, min=0, max=1_000_000)
    #: glibc malloc arenas (M_ARENA_MAX, set before any other thread starts; 0: glibc's default,
    #: 8 per core): each thread that allocates under contention gets its own, and memory freed
    #: in one is never reused by another (docs/reliability.md, the soak)
    malloc_arena_max: int = rule(2, min=0, max=1024)
    #: malloc_trim(0) in the slack this often (s; 0: never): the arenas' free pages back to the system
    malloc_trim_s: float = rule(60.0, min=0.0, max=86400.0)
    #: vision rate when no procedure runs (Hz; 0 = every frame): the status and the live view
    #: need a few frames a second, not 30
    idle_vision_hz: float = rule(5.0, min=0.0, max=1000.0)
    #: status publications when no procedure runs (Hz; 0 = every ``status_every`` ticks), and
    #: at once whenever the mode, the result, the target, the stage or an event changes
    idle_status_hz: float = rule(5.0, min=0.0, max=1000.0)
    #: the same while a procedure runs (its progress)
    busy_status_hz: float = rule(10.0, min=0.0, max=1000.0)
    #: a running procedure that waits for a frame (of a pulse's result) is woken by its arrival, and
    #: an idle loop by a request, instead of waiting for the next deadline; the schedule restarts
    #: from that tick (a command still leaves at most once per period)
    wake_on_arrival: bool = True
    #: once found, measure the mark around the last fit (``daemon.vision.track``; the full-frame
    #: search only when that loses it)
    roi_tracking: bool = True
    #: per-phase budgets (ms): a phase over its budget is counted (``phases_ms`` in the status)
    read_budget_ms: float = rule(1.0, gt=0.0, max=1000.0)
    sense_budget_ms: float = rule(5.0, gt=0.0, max=1000.0)
    decide_budget_ms: float = rule(5.0, gt=0.0, max=1000.0)
    act_budget_ms: float = rule(1.0, gt=0.0, max=1000.0)
    record_budget_ms: float = rule(2.0, gt=0.0, max=1000.0)
    #: how late a tick may wake (ms): later wake-ups are counted (``phases_ms["lateness"]``)
    lateness_budget_ms: float = rule(0.5, gt=0.0, max=1000.0)

    def __post_init__(self) -> None:
        check_rules(self, "realtime")
        if self.others_priority and self.others_priority >= self.priority:
            raise ConfigError(f"realtime.others_priority = {self.others_priority!r}: expected below priority = "
                              f"{self.priority!r} (the loop must preempt the other threads)")
        if len(set(self.cpus)) != len(self.cpus):
            raise ConfigError(f"realtime.cpus = {list(self.cpus)!r}: expected distinct CPU numbers")

    def budgets_ms(self) -> dict[str, float]:
        return {p: getattr(self, f"{p}_budget_ms") for p in (*PHASES, "lateness")}


# --------------------------------------------------------------------------- applying them
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT); None when done, else why not.

    MCL_ONFAULT (Linux 4.4) locks pages as they are first touched instead of populating every
    mapping at once: without it the threads' stacks and the libraries' arenas (Zenoh's, Rerun's)
    became resident in full here (3.3 GB RSS for a daemon that uses ~0.3 GB). A page's first
    touch is then a minor fault (µs); none is ever paged out."""
    try:
        libc = _libc()
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
            return None
        err = ctypes.get_errno()
        if err == errno.EINVAL and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:  # a kernel before 4.4
            return None
        err = ctypes.get_errno()
        return f"mlockall refused ({os.strerror(err)}): memory not locked (LimitMEMLOCK=infinity allows it)"
    except (OSError, AttributeError) as exc:
        return f"mlockall unavailable ({exc}): memory not locked"


def _timer_slack_1ns() -> None:
    try:
        _libc().prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)  # the calling thread's timer slack: 1 ns
    except (OSError, AttributeError):
        pass


@dataclass
class Applied:
    """What ``apply_realtime`` did: the loop thread's id, and one line per setting."""

    tid: int
    realtime: bool = False
    lines: list[str] = field(default_factory=list)  # ("info" | "warn", message)
    levels: list[str] = field(default_factory=list)

    def say(self, level: str, message: str) -> None:
        self.levels.append(level)
        self.lines.append(message)


def apply_realtime(cfg: RealtimeConfig) -> Applied:
    """Apply ``cfg`` to the calling thread (the loop's); never raises for a refusal."""
    out = Applied(tid=threading.get_native_id())
    if cfg.cpus:
        try:
            os.sched_setaffinity(0, set(cfg.cpus))
            out.say("info", f"loop thread on CPU(s) {sorted(cfg.cpus)}")
        except (OSError, ValueError) as exc:
            out.say("warn", f"CPU affinity {list(cfg.cpus)} refused ({exc}): the loop runs on any CPU")
    if cfg.policy != "other":
        pol = os.SCHED_FIFO if cfg.policy == "fifo" else os.SCHED_RR
        name = f"SCHED_{cfg.policy.upper()} priority {cfg.priority}"
        try:
            os.sched_setscheduler(0, pol, os.sched_param(cfg.priority))
            out.realtime = True
            _timer_slack_1ns()
            out.say("info", f"loop thread runs {name}")
        except (OSError, PermissionError) as exc:
            out.say("warn", f"{name} not permitted ({exc.strerror or exc}): the loop runs with normal "
                            "scheduling (docs/realtime.md: LimitRTPRIO=, CPUSchedulingPolicy=)")
    if cfg.vision_threads:
        try:
            import cv2

            cv2.setNumThreads(cfg.vision_threads)
            out.say("info", f"OpenCV on {cfg.vision_threads} thread(s)")
        except ImportError:
            pass
    if cfg.others_nice and not cfg.others_priority:
        why = renice_others(out.tid, cfg.others_nice)
        out.say("warn" if why else "info", why or f"the other threads at nice {cfg.others_nice}")
    if cfg.others_priority and out.realtime:
        try:
            for tid in _other_tids(out.tid):
                _set_other(tid, 0, cfg.others_priority)
            out.say("info", f"the other threads run SCHED_FIFO priority {cfg.others_priority}")
        except OSError as exc:
            out.say("warn", f"SCHED_FIFO {cfg.others_priority} for the other threads refused ({exc}): normal")
    if cfg.lock_memory:
        why = lock_memory()
        out.say("warn" if why else "info", why or "memory locked (mlockall MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT)")
    if cfg.gc_in_slack:
        gc.collect()
        gc.freeze()  # the start-up heap is never scanned again
        gc.disable()
        out.say("info", f"garbage collector: start-up heap frozen ({gc.get_freeze_count()} objects), "
                        "young collections in the slack after a tick")
    return out


def restore_gc() -> None:
    """Undo ``gc.disable()`` (the loop has ended)."""
    gc.enable()


def _other_tids(loop_tid: int) -> list[int]:
    try:
        return [t for t in map(int, os.listdir("/proc/self/task")) if t != loop_tid]
    except OSError:  # not Linux
        return []


def demote_inherited(loop_tid: int, nice: int = 0, priority: int = 0) -> int:
    """Put every thread of this process but ``loop_tid`` that runs a real-time priority above
    ``priority`` back to it (0: normal scheduling at ``nice``); returns how many were. Linux
    only (``/proc/self/task``)."""
    n = 0
    for tid in _other_tids(loop_tid):
        try:
            if (os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR)
                    and os.sched_getparam(tid).sched_priority > priority):
                _set_other(tid, nice, priority)
                n += 1
        except OSError:  # the thread ended meanwhile
            pass
    return n


def _set_other(tid: int, nice: int, priority: int) -> None:
    if priority:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return
    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    if nice:
        os.setpriority(os.PRIO_PROCESS, tid, nice)


def renice_others(loop_tid: int, nice: int) -> str | None:
    """Set the nice value of every thread but ``loop_tid``; None when done, else why not."""
    for tid in _other_tids(loop_tid):
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except PermissionError as exc:
            return f"nice {nice} for the other threads refused ({exc.strerror}): they keep their priority"
        except OSError:  # the thread ended meanwhile
            pass
    return None


class Slack:
    """Work the loop does after a tick, before it sleeps (never inside a tick).

    Args:
        cfg: the real-time settings.
        loop_tid: the loop thread's native id (``Applied.tid``), or None.
        clock: the monotonic clock (s).
        gc_threshold: young objects that make a collection due (Python's own default 700).
    """

    def __init__(self, cfg: RealtimeConfig, loop_tid: int | None, clock: Callable[[], float],
                 gc_threshold: int | None = None):
        self.cfg, self.loop_tid, self.clock = cfg, loop_tid, clock
        self.gc_threshold = gc_threshold or gc.get_threshold()[0] or 700
        self.collections = [0, 0, 0]
        self.gc_ms: list[float] = []  # the last collections' durations (ms)
        self.gc_max_ms = 0.0
        self.demoted = 0
        self._ticks = 0
        from daemon.io.memory import Trimmer

        self.trimmer = Trimmer(cfg.malloc_trim_s, clock)

    def run(self, next_deadline_s: float) -> None:
        self._ticks += 1
        if self.cfg.gc_in_slack:
            self._collect(next_deadline_s)
        now = self.clock()
        if (next_deadline_s - now) * 1e3 >= self.cfg.gc_min_slack_ms:
            self.trimmer.maybe(now)
        if self.loop_tid is not None and self.cfg.demote_every and self._ticks % self.cfg.demote_every == 0:
            self.demoted += demote_inherited(self.loop_tid, self.cfg.others_nice, self.cfg.others_priority)

    def _collect(self, next_deadline_s: float) -> None:
        c0, c1, c2 = gc.get_count()
        if c0 < self.gc_threshold:
            return
        forced = c0 > 20 * self.gc_threshold  # never let garbage grow without bound
        if not forced and (next_deadline_s - self.clock()) * 1e3 < self.cfg.gc_min_slack_ms:
            return
        # Python's own promotion rule: an older generation when its count says so
        gen = 2 if c2 >= 10 and c1 >= 10 else 1 if c1 >= 10 else 0
        a = self.clock()
        gc.collect(gen)
        ms = (self.clock() - a) * 1e3
        self.collections[gen] += 1
        self.gc_max_ms = max(self.gc_max_ms, ms)
        self.gc_ms.append(ms)
        del self.gc_ms[:-200]

    def summary(self) -> dict[str, float]:
        g = sorted(self.gc_ms)
        return {"collections_young": self.collections[0], "collections_gen1": self.collections[1],
                "collections_gen2": self.collections[2], "gc_p50_ms": g[len(g) // 2] if g else 0.0,
                "gc_max_ms": self.gc_max_ms, "demoted_threads": self.demoted,
                "malloc_trims": self.trimmer.trims, "malloc_trim_max_ms": round(self.trimmer.max_ms, 3)}


# ------------------------------------------------------------------------- the phase budget
class PhaseBudget:
    """Durations of each phase of the last ``window`` ticks, and how many went over budget.

    ``add(durations_ms)`` per tick (a mapping phase -> ms, and "lateness": how late the tick
    woke); ``summary()`` -> {phase: {"p50", "p99", "max", "max_ever", "budget", "over"}}: p50,
    p99 and max over the window, ``max_ever`` and ``over`` since start. The summary is computed
    at most every ``every`` ticks and cached (a status may be asked for each tick).
    """

    def __init__(self, budgets_ms: Mapping[str, float], window: int = 2000, every: int = 33):
        if window < 1 or every < 1:
            raise ConfigError(f"window = {window!r}, every = {every!r}: expected integers >= 1")
        self.budgets_ms = dict(budgets_ms)
        self.window, self.every = window, every
        self._buf = np.zeros((len(KEYS), window))
        self._n = 0
        self.over = dict.fromkeys(KEYS, 0)
        self.max_ms = dict.fromkeys(KEYS, 0.0)
        self._cached: dict[str, dict[str, float]] | None = None
        self._cached_at = -1

    def add(self, durations_ms: Mapping[str, float]) -> None:
        i = self._n % self.window
        for k, p in enumerate(KEYS):
            d = float(durations_ms.get(p, 0.0))
            self._buf[k, i] = d
            if d > self.budgets_ms.get(p, math.inf):
                self.over[p] += 1
            if d > self.max_ms[p]:
                self.max_ms[p] = d
        self._n += 1

    @property
    def ticks(self) -> int:
        return self._n

    def summary(self) -> dict[str, dict[str, float]]:
        if self._cached is not None and self._n - self._cached_at < self.every:
            return self._cached
        n = min(self._n, self.window)
        out: dict[str, dict[str, float]] = {}
        # one call for every phase (a call per phase cost ~2 ms a second)
        q = np.percentile(self._buf[:, :n], (50, 99), axis=1) if n else np.zeros((2, len(KEYS)))
        top = self._buf[:, :n].max(axis=1) if n else np.zeros(len(KEYS))
        for k, p in enumerate(KEYS):
            p50, p99, wmax = float(q[0, k]), float(q[1, k]), float(top[k])
            out[p] = {"p50": round(float(p50), 4), "p99": round(float(p99), 4), "max": round(wmax, 4),
                      "max_ever": round(self.max_ms[p], 4), "budget": self.budgets_ms.get(p, math.inf),
                      "over": self.over[p]}
        self._cached, self._cached_at = out, self._n
        return out


class PhaseClock:
    """Times one tick's phases on ``clock``: ``lap = start(t0)`` at the tick's start, then
    ``lap()`` after each of read, sense, decide, act and record; the fifth lap hands the tick's
    durations to ``budget``. ``laps_ms()`` during the tick: the phases so far (ms), with the
    previous tick's record phase in the record slot (this tick's is not over yet)."""

    def __init__(self, clock: Callable[[], float], budget: PhaseBudget):
        self.clock, self.budget = clock, budget
        self._t: list[float] = []
        self.prev_record_ms = 0.0
        self._lateness_ms = 0.0

    def start(self, t0: float, lateness_s: float = 0.0) -> Callable[[], None]:
        self._t = [t0]
        self._lateness_ms = lateness_s * 1e3
        return self.lap

    def lap(self) -> None:
        t = self._t
        t.append(self.clock())
        if len(t) == len(PHASES) + 1:
            d = self._durations()
            self.prev_record_ms = d[-1]
            self.budget.add({**dict(zip(PHASES, d)), "lateness": self._lateness_ms})

    def _durations(self) -> list[float]:
        t = self._t
        return [(t[i + 1] - t[i]) * 1e3 for i in range(len(t) - 1)]

    def laps_ms(self) -> tuple[float, ...]:
        d = self._durations()[: len(PHASES) - 1]
        d += [0.0] * (len(PHASES) - 1 - len(d))
        return (*d, self.prev_record_ms)


__all__ = ["Applied", "PHASES", "PhaseBudget", "PhaseClock", "RealtimeConfig", "Slack", "apply_realtime", "demote_inherited",
           "lock_memory", "restore_gc"]
