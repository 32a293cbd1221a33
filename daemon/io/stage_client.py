"""The daemon's side of the stage protocol: own the stage, send commands, keep the newest state and frame.

Callbacks only decode and store the newest value (and append events); nothing here blocks the
caller except ``claim()`` (one query, also made by the first motion command when this client
does not hold the stage's lease yet) and the explicit ``wait_*`` helpers, which wait on a
condition with a deadline.

Ownership (protocol version 3: the lease of version 2, its commands signed): each client has a fresh ``src`` per run
(``<name>-<pid>-<random>``), so a restarted daemon is never taken for its predecessor. Motion
(``pulse``, ``jog``, ``home``) needs the stage's lease: ``claim()`` declares the owner's
liveliness token ``nanoalign/<station>/stage/owner/<src>`` and asks ``stage/claim``; the lease
lasts as long as the token (``close()`` or the end of the session releases it, and the stage
goes to 0 V at once). ``stop`` needs no lease. A client that only observes never claims.
"""

from __future__ import annotations

import collections
import os
import re
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from daemon.errors import ProtocolError, StageError
from daemon.io import messages as msg
from daemon.io import qos
from daemon.io.keys import StationKeys


#: stage events saying a command was not executed (their ``reason`` says why: msg.DROP_REASONS)
DROPPED_KINDS = ("expired", "rejected", "stale", "cancelled")
#: how often ``wait_for`` looks at the state of a ``latest_state`` client (s)
STATE_POLL_S = 0.002
#: commands that need the stage's lease
MOTION_OPS = ("pulse", "jog", "home")


class StageOwnedError(StageError):
    """Another sender holds the stage's lease: "stage <station> is owned by <src> since <time>"."""


def fresh_src(name: str) -> str:
    """``<name>-<pid>-<8 hex>``: unique per run, a valid key chunk of at most 64 characters."""
    tail = f"-{os.getpid()}-{secrets.token_hex(4)}"
    name = re.sub(r"[/*$?#@\s]", "_", name or "nanoalign")[: 64 - len(tail)]
    return name + tail


class StageCommands:
    """The command shortcuts every stage link offers on top of its ``send`` and ``events``."""

    events: collections.deque[msg.StageEvent]

    def send(self, op: str, vx: float = 0.0, vy: float = 0.0, on_s: float = 0.010, ttl_s: float = 0.1) -> int:
        raise NotImplementedError

    def claim(self, timeout_s: float = 2.0) -> Any:
        """Take the stage's lease before moving it; an in-process link has none (no-op)."""
        return None

    def pulse(self, vx: float, vy: float, on_s: float = 0.010, ttl_s: float = 0.1) -> int:
        return self.send("pulse", vx, vy, on_s, ttl_s)

    def stop(self) -> int:
        return self.send("stop")

    def dropped(self, cmd_seq: int) -> msg.StageEvent | None:
        """The stage's event saying it did not execute this link's command ``cmd_seq``, if any.

        Its ``kind`` is one of DROPPED_KINDS, its ``reason`` the cause (``stale``, ``not the owner``,
        ``expired``, ``queue full``, ``malformed``, ``fault``, ``stopped``, ``lease released``) and
        its ``message`` the stage's words.
        """
        src = getattr(self, "src", "")
        # list() copies the deque in one step, safe against a callback appending meanwhile
        return next((e for e in reversed(list(self.events))
                     if e.cmd_seq == cmd_seq and e.kind in DROPPED_KINDS and (not e.src or e.src == src)), None)


class StageClient(StageCommands):
    """Command a stage (simulated or hardware) and observe it over a Zenoh session."""

    def __init__(self, session: zenoh.Session, station: str, src: str | None = None,
                 subscribe_frames: bool = True, subscribe_truth: bool = False, auto_claim: bool = True,
                 latest_state: bool = False):
        """``src``: a name for this sender; the wire ``src`` is ``fresh_src(src or station)``.
        ``auto_claim``: the first motion command claims the lease (StageOwnedError if it is
        held by another sender); with False, motion without ``claim()`` is refused by the stage.
        ``latest_state``: Zenoh keeps only the newest state, in a ring of one, and ``state``
        decodes it when asked: no Python thread is woken for each of the stage's 100 states a
        second. For a loop that reads the state once a tick; ``wait_for`` then polls every
        ``STATE_POLL_S``."""
        self.session = session
        self.station = station
        self.keys = StationKeys(station)
        self.src = fresh_src(src or station)
        self.key = secrets.token_hex(16)  # signs this client's commands; the stage learns it from the claim
        self.auto_claim = auto_claim
        self.lease: msg.LeaseReply | None = None  # the last granted claim
        self._lease_at = -1e9
        self._owner_token: Any = None
        self._seq = 0
        self._cond = threading.Condition()
        self._state: msg.StageState | None = None
        self._state_lock = threading.Lock()
        self.frame: msg.Frame | None = None
        self.truth: dict[str, msg.SimTruth] = {}
        self.events: collections.deque[msg.StageEvent] = collections.deque(maxlen=1000)
        self.bad_messages = 0
        self.frames_received = 0
        self.frame_latency_s: collections.deque[float] = collections.deque(maxlen=10_000)
        self.alive = False
        self.on_frame: Callable[[msg.Frame], None] | None = None  # told of each new frame (its thread)
        k = self.keys
        self._pub = session.declare_publisher(k.stage_cmd, **qos.COMMAND)
        states = session.declare_subscriber(k.stage_state, zenoh.handlers.RingChannel(1) if latest_state
                                            else self._on_state)
        self._state_ring = states if latest_state else None
        self._subs = [
            states,
            session.declare_subscriber(k.stage_event, self._on_event),
            session.liveliness().declare_subscriber(k.stage_alive, self._on_alive, history=True),
        ]
        if subscribe_frames:
            self._subs.append(session.declare_subscriber(k.camera_frame, self._on_frame))
        if subscribe_truth:
            self._subs.append(session.declare_subscriber(k.sim_truth, self._on_truth))

    def close(self) -> None:
        """Undeclare everything; the owner token's withdrawal releases the lease (0 V on the stage)."""
        self.release()
        for s in self._subs:
            s.undeclare()
        self._pub.undeclare()

    # ------------------------------------------------------------------ ownership
    @property
    def owner(self) -> str:
        """The lease's owner as the newest state reports it ("" = none, or no state yet)."""
        st = self.state
        return st.owner if st is not None else ""

    @property
    def is_owner(self) -> bool:
        return self.owner == self.src

    def claim(self, timeout_s: float = 2.0) -> msg.LeaseReply:
        """Take the stage's lease (or confirm it); StageOwnedError names the owner when it is held.

        Declares the owner token first (the lease lasts as long as it), then asks ``stage/claim``.
        StageError when no stage answers (not running, or access control denies the query).
        """
        if self._owner_token is None:
            self._owner_token = self.session.liveliness().declare_token(self.keys.stage_owner(self.src))
        reply: msg.LeaseReply | None = None
        for r in self.session.get(self.keys.stage_claim, payload=msg.encode_claim(self.src, self.key), timeout=timeout_s):
            if r.ok is not None:
                reply = msg.decode_lease(r.ok.payload.to_bytes())
                break
            text = r.err.payload.to_string()
            try:
                text = msg.decode_lease(text).message
            except ProtocolError:
                pass
            self.release()
            raise StageError(f"claim of stage {self.station} failed: {text}")
        if reply is None:
            self.release()
            raise StageError(f"no stage answered the claim on {self.keys.stage_claim} (not running, or access denied)")
        if not reply.granted:
            self.release()
            if reply.owner:
                raise StageOwnedError(f"stage {self.station} is owned by {msg.owner_text(reply.owner, reply.since_ns)}")
            raise StageError(f"claim of stage {self.station} refused: {reply.message}")
        self.lease = reply
        self._lease_at = time.monotonic()
        # from here on the newest state is one that knows us as the owner (its cmd_seq is ours)
        self.wait_for(lambda c: c.state is not None and c.state.owner == self.src, timeout_s,
                      f"a state of stage {self.station} naming {self.src} its owner")
        return reply

    def release(self) -> None:
        """Give the lease back (withdraw the owner token): the stage goes to 0 V and is free."""
        token, self._owner_token = self._owner_token, None
        self.lease = None
        if token is not None:
            try:
                token.undeclare()
            except Exception:  # the session may be closed already: the lease went with it
                pass

    def _ensure_lease(self) -> None:
        # a state naming us, or a grant just now (before any state could say so): no query
        if self._owner_token is not None and (self.is_owner or time.monotonic() - self._lease_at < 0.5):
            return
        self.claim()

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> msg.StageState | None:
        """The newest state received (None before the first)."""
        if self._state_ring is not None:
            with self._state_lock:
                sample = self._state_ring.try_recv()
                if sample is not None:
                    self._state = self._decode_state(sample) or self._state
        return self._state

    def _decode_state(self, sample: zenoh.Sample) -> msg.StageState | None:
        try:
            return msg.decode_state(sample.payload.to_bytes())
        except ProtocolError:
            self.bad_messages += 1
            return None

    # ------------------------------------------------------------------ callbacks
    def _store(self, fn: Callable[[], None]) -> None:
        with self._cond:
            fn()
            self._cond.notify_all()

    def _on_state(self, sample: zenoh.Sample) -> None:
        st = self._decode_state(sample)
        if st is not None:
            self._store(lambda: setattr(self, "_state", st))

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = msg.decode_event(sample.payload.to_bytes())
        except ProtocolError:
            self.bad_messages += 1
            return
        self._store(lambda: self.events.append(ev))

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            fr = msg.decode_frame(sample.payload.to_bytes())
        except ProtocolError:
            self.bad_messages += 1
            return
        self.frame_latency_s.append((time.time_ns() - fr.stamp_ns) * 1e-9)

        def put() -> None:
            self.frame = fr
            self.frames_received += 1

        self._store(put)
        if self.on_frame is not None:
            self.on_frame(fr)

    def _on_truth(self, sample: zenoh.Sample) -> None:
        try:
            t = msg.decode_truth(sample.payload.to_bytes())
        except ProtocolError:
            self.bad_messages += 1
            return
        self._store(lambda: self.truth.__setitem__(t.source, t))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._store(lambda: setattr(self, "alive", sample.kind == zenoh.SampleKind.PUT))

    # ------------------------------------------------------------------ commands
    def send(self, op: str, vx: float = 0.0, vy: float = 0.0, on_s: float = 0.010, ttl_s: float = 0.1) -> int:
        """Publish one command; returns its seq. Invalid values raise ProtocolError, nothing sent.

        A motion command first claims the lease when this client does not hold it (``auto_claim``);
        StageOwnedError when another sender does, nothing sent. ``stop`` never needs the lease.
        """
        if op in MOTION_OPS and self.auto_claim:
            self._ensure_lease()
        cmd = self.sign(msg.StageCommand(seq=self._seq + 1, op=op, vx=vx, vy=vy, on_s=on_s, ttl_s=ttl_s,
                                         stamp_ns=time.time_ns(), src=self.src))
        self._seq += 1
        self._pub.put(msg.encode_command(cmd))
        return cmd.seq

    def sign(self, cmd: msg.StageCommand) -> msg.StageCommand:
        """``cmd`` signed with this client's lease key (the stage obeys its owner's signed commands only)."""
        return msg.sign_command(self.key, cmd)

    # ------------------------------------------------------------------ waiting
    def wait_for(self, predicate: Callable[["StageClient"], Any], timeout_s: float, what: str = "condition") -> Any:
        """Wait until ``predicate(self)`` is truthy; raise StageError naming ``what`` on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate(self)
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise StageError(f"timed out after {timeout_s} s waiting for {what}")
                self._cond.wait(min(left, STATE_POLL_S) if self._state_ring is not None else left)

    def truth_after(self, source: str, after_ns: int, timeout_s: float = 5.0) -> msg.SimTruth:
        """The simulator's truth (``source`` "frame" or "state") of a frame exposed, or a state
        taken, after ``after_ns`` (CLOCK_REALTIME). The newest truth in hand is not enough to judge
        a result by: on a loaded machine this client's callbacks can lag, and a truth published
        before the result (before its last pulse) may arrive after it."""
        def newer(c: "StageClient") -> msg.SimTruth | None:
            t = c.truth.get(source)
            return t if t is not None and t.stamp_ns > after_ns else None
        return self.wait_for(newer, timeout_s, f"the simulator's {source} truth after {after_ns} ns")

    def wait_alive(self, timeout_s: float = 10.0) -> None:
        self.wait_for(lambda c: c.alive and c.state is not None, timeout_s, "the stage to come up")

    def wait_done(self, cmd_seq: int, timeout_s: float = 2.0) -> msg.StageState:
        """Wait for a state that reports ``cmd_seq`` executed and the output back at 0 V.

        ``cmd_seq`` counts the owner's commands: the state must also name this client the owner.
        A refusal of the command (``dropped``) raises StageError with the stage's reason.
        """
        def done(c: "StageClient") -> Any:
            st = c.state
            if st is not None and st.owner == c.src and st.cmd_seq >= cmd_seq and st.output_v == (0.0, 0.0):
                return st
            return c.dropped(cmd_seq)

        out = self.wait_for(done, timeout_s, f"command {cmd_seq} to finish")
        if isinstance(out, msg.StageEvent):
            raise StageError(f"command {cmd_seq} not executed ({out.kind}, {out.reason}): {out.message}")
        return out

    def wait_event(self, kind: str, timeout_s: float, after_seq: int = 0) -> msg.StageEvent:
        return self.wait_for(
            lambda c: next((e for e in c.events if e.kind == kind and e.seq > after_seq), None),
            timeout_s, f"a {kind!r} event")

    def wait_frame(self, after_seq: int, timeout_s: float = 2.0) -> msg.Frame:
        return self.wait_for(lambda c: c.frame if c.frame is not None and c.frame.seq > after_seq else None,
                             timeout_s, f"a frame after {after_seq}")

    def query_info(self, timeout_s: float = 2.0) -> dict[str, Any]:
        """Ask the stage what it is; raise StageError when nobody answers (gone or access denied)."""
        for reply in self.session.get(self.keys.stage_info, timeout=timeout_s):
            if reply.ok is not None:
                return msg.decode_info(reply.ok.payload.to_bytes())
            raise StageError(f"stage info query failed: {reply.err.payload.to_string()}")
        raise StageError(f"no stage answered on {self.keys.stage_info} (not running, or access denied)")
