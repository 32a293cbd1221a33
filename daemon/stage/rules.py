"""Every rule of the stage protocol (docs/protocol.md), once, with no sockets, threads or clocks.

``StageRules`` is the protocol's state: the owner's lease, the last ``seq`` accepted from it, the
pulse queue, the active pulse, the held jog and the output voltages. The server feeds it what
arrives (raw command payloads with their receipt time, claims, owner tokens appearing and going)
and asks it once per output quantum what to apply (``tick(now)``). Whatever it decides to say is
appended to ``events``, which the server drains and publishes. Times are seconds on the server's
monotonic clock, passed in, so a unit test steps them by hand.

Rules (each is tested by ``nanoalign conformance`` against a running stage process):

- validation: a malformed command is ``rejected`` (reason ``malformed``) and changes nothing;
- ``stop`` from anyone is obeyed at once, whatever its seq: 0 V, queue and jog dropped;
- ownership: motion (``pulse``, ``jog``, ``home``) only from the lease's owner, signed with the key
  of its claim; others (another ``src``, or the owner's ``src`` without that signature: a forger)
  are ``rejected`` (reason ``not the owner``) and change nothing, not even the seq; the lease ends
  when its owner's token goes (0 V now);
- order: an owner's command whose seq is not above the last accepted one is ``stale``;
- ``pulse``: queued (at most ``max_pending``; more ``rejected``, reason ``queue full``); one
  that has not started within its ``ttl_s`` of receipt ``expired`` unexecuted;
- ``jog``: held until ``ttl_s`` after receipt, refreshed by the next jog; else ``deadman``, 0 V;
- a hardware fault holds 0 V and refuses motion (reason ``fault``).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from daemon.errors import ProtocolError
from daemon.io import messages as msg

MAX_PENDING_PULSES = 16


@dataclass
class _Active:
    vx: float
    vy: float
    quanta_left: int
    cmd_seq: int


@dataclass
class Lease:
    """Who may move the stage. ``since_ns``: CLOCK_REALTIME of the grant."""

    owner: str = ""
    since_ns: int = 0
    granted_at_s: float = 0.0
    token_seen: bool = False
    key: str = ""  # the owner's signing key (hex), from its claim


@dataclass(frozen=True)
class Plan:
    """What the server applies this quantum: ``output`` (None = 0 V) and a home to run."""

    output: tuple[float, float] | None
    home_seq: int | None = None


@dataclass
class StageRules:
    quantum_s: float  # the output tick (s): pulses are whole numbers of it
    max_on_s: float = 1.0
    max_pending: int = MAX_PENDING_PULSES
    #: a claimed lease whose owner token has not appeared this long after the claim is released
    claim_grace_s: float = 2.0
    events: list[msg.StageEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.lease = Lease()
        self.tokens: dict[str, float] = {}  # owner tokens present -> when they appeared
        self.last_seq = -1  # last seq accepted from the current owner
        self.cmd_seq = -1
        self.output_v = (0.0, 0.0)
        self.pulses = 0
        self.fault = ""
        self._pending: collections.deque[tuple[msg.StageCommand, float]] = collections.deque()
        self._active: _Active | None = None
        self._jog: tuple[msg.StageCommand, float] | None = None
        self._home: int | None = None
        self._event_seq = 0
        self._limits = ((False, False), (False, False))
        self.wall_ns = lambda: 0  # CLOCK_REALTIME source for stamps; the server sets time.time_ns

    # ------------------------------------------------------------------------- events
    def event(self, kind: str, message: str, cmd_seq: int = -1, held_s: float = 0.0, src: str = "",
              reason: str = "") -> None:
        self._event_seq += 1
        self.events.append(msg.StageEvent(seq=self._event_seq, stamp_ns=self.wall_ns(), kind=kind,
                                          message=message, cmd_seq=cmd_seq, held_s=held_s, src=src,
                                          reason=reason))

    def drain_events(self) -> list[msg.StageEvent]:
        out, self.events = self.events, []
        return out

    # ------------------------------------------------------------------------- lease
    def owner_text(self) -> str:
        return msg.owner_text(self.lease.owner, self.lease.since_ns)

    def claim(self, src: str, now: float, key: str) -> msg.LeaseReply:
        """A claim query: granted when the lease is free, or already ``src``'s under the same key
        (a claim in the owner's name with another key is a forger's, and refused)."""
        lease = self.lease
        if not msg.valid_owner(src):
            return msg.LeaseReply(granted=False, owner=lease.owner, since_ns=lease.since_ns,
                                  message=f"src = {src!r}: an owner needs 1-64 characters without / * $ ? # @ or spaces")
        if lease.owner and (lease.owner != src or key != lease.key):
            return msg.LeaseReply(granted=False, owner=lease.owner, since_ns=lease.since_ns,
                                  message=f"owned by {self.owner_text()}")
        if not lease.owner:
            self._grant(src, now, "claimed", key)
        return msg.LeaseReply(granted=True, owner=src, since_ns=self.lease.since_ns, message="granted")

    def _grant(self, src: str, now: float, how: str, key: str) -> None:
        self.lease = Lease(owner=src, since_ns=self.wall_ns(), granted_at_s=now, token_seen=src in self.tokens,
                           key=key)
        # a new owner starts its seq afresh, and the state's cmd_seq speaks of its commands only
        self.last_seq = -1
        self.cmd_seq = -1
        self.event("owner", f"lease {how} by {src}", src=src, reason="granted")

    def release(self, why: str, reason: str = "lease released") -> None:
        """End the lease: 0 V now, queue and jog dropped."""
        owner = self.lease.owner
        if not owner:
            return
        self._cancel_all(reason, f"{why}: 0 V")
        self.lease = Lease()
        self.last_seq = -1
        self.event("owner", f"lease of {owner} released: {why}; 0 V", src=owner, reason="released")

    def token_put(self, src: str, now: float) -> None:
        self.tokens.setdefault(src, now)
        if self.lease.owner == src:
            self.lease.token_seen = True
        # a free stage adopts no token: a restarted stage knows no key, so its owner claims again

    def token_gone(self, src: str, now: float) -> None:
        self.tokens.pop(src, None)
        if self.lease.owner == src:
            self.release(f"owner {src}'s token gone (its session closed or died)")

    def _check_lease(self, now: float) -> None:
        lease = self.lease
        if lease.owner and not lease.token_seen and now - lease.granted_at_s > self.claim_grace_s:
            self.release(f"owner {lease.owner}'s token did not appear within {self.claim_grace_s} s of its claim")

    # ------------------------------------------------------------------------- commands
    def _cancel_all(self, reason: str, why: str) -> None:
        """Drop the queue, the active pulse and the jog: 0 V from now on."""
        for cmd, _ in self._pending:
            self.event("cancelled", f"pulse {cmd.seq} dropped unexecuted: {why}", cmd.seq, src=cmd.src,
                       reason=reason)
        self._pending.clear()
        self._active, self._jog = None, None
        self.output_v = (0.0, 0.0)

    def command(self, raw: bytes, received: float) -> None:
        """One command as it arrived (receipt time ``received``)."""
        try:
            cmd = msg.decode_command(raw, max_on_s=self.max_on_s)
        except ProtocolError as exc:
            self.event("rejected", f"malformed command: {exc}", reason="malformed")
            return
        owner = self.lease.owner
        is_owner = bool(owner) and cmd.src == owner and msg.mac_valid(self.lease.key, cmd)
        if cmd.op == "stop":  # always obeyed, from anyone, whatever its seq
            self._cancel_all("stopped", f"stop from {cmd.src or 'an anonymous sender'}")
            if is_owner:
                self.cmd_seq = max(self.cmd_seq, cmd.seq)
                self.last_seq = max(self.last_seq, cmd.seq)
            self.event("stopped", "stop command: 0 V, queue cleared", cmd.seq, src=cmd.src, reason="stopped")
            return
        if not is_owner:
            who = f"owned by {self.owner_text()}" if owner else "no owner: claim the stage first"
            if owner and cmd.src == owner:  # the owner's name without its signature: a forger
                who += ", and the command is not signed with the owner's lease key"
            self.event("rejected", f"not the owner: {cmd.op} {cmd.seq} from {cmd.src!r} refused ({who})",
                       cmd.seq, src=cmd.src, reason="not the owner")
            return
        if cmd.seq <= self.last_seq:
            self.event("stale", f"command seq {cmd.seq} <= last seq {self.last_seq} from {cmd.src!r}: ignored",
                       cmd.seq, src=cmd.src, reason="stale")
            return
        if self.fault:
            self.event("rejected", f"stage fault ({self.fault}): {cmd.op} {cmd.seq} refused", cmd.seq,
                       src=cmd.src, reason="fault")
            self.last_seq = cmd.seq
            return
        if cmd.op == "pulse" and len(self._pending) >= self.max_pending:
            self.event("rejected", f"pulse queue full ({self.max_pending}): command dropped", cmd.seq,
                       src=cmd.src, reason="queue full")
            self.last_seq = cmd.seq
            return
        self.last_seq = cmd.seq
        if cmd.op == "home":
            self._cancel_all("stopped", "home")
            self._home = cmd.seq
        elif cmd.op == "jog":
            self._cancel_all("stopped", "a jog replaces queued pulses")
            self._jog = (cmd, received)
        else:  # pulse
            self._jog = None
            self._pending.append((cmd, received))

    # ------------------------------------------------------------------------- the output tick
    def set_fault(self, fault: str) -> None:
        """A hardware fault (from the motion driver): hold 0 V until it clears."""
        if fault and fault != self.fault:
            self._cancel_all("fault", f"stage fault: {fault}")
            self.event("fault", f"stage fault: {fault}; 0 V, motion refused", self.cmd_seq, reason="fault")
        elif not fault and self.fault:
            self.event("fault", "stage fault cleared", self.cmd_seq, reason="cleared")
        self.fault = fault

    def tick(self, now: float) -> Plan:
        """The voltages for this quantum (expiry and dead-man applied), and a home to run."""
        self._check_lease(now)
        if self._home is not None:
            seq, self._home = self._home, None
            self.output_v = (0.0, 0.0)
            return Plan(None, home_seq=seq)
        if self._active is None:
            while self._pending:
                cmd, received = self._pending.popleft()
                if now - received > cmd.ttl_s:
                    self.event("expired", f"pulse not started within its ttl {cmd.ttl_s} s: dropped", cmd.seq,
                               src=cmd.src, reason="expired")
                    continue
                self._active = _Active(cmd.vx, cmd.vy, max(1, round(cmd.on_s / self.quantum_s)), cmd.seq)
                self.cmd_seq = cmd.seq
                break
        out: tuple[float, float] | None = None
        if self._active is not None:
            a = self._active
            a.quanta_left -= 1
            if a.quanta_left <= 0:
                self._active = None
            out = (a.vx, a.vy)
        elif self._jog is not None:
            cmd, received = self._jog
            if now - received > cmd.ttl_s:
                self._jog = None
                self.event("deadman", f"no jog refresh within ttl {cmd.ttl_s} s: 0 V", cmd.seq,
                           held_s=now - received, src=cmd.src, reason="deadman")
            else:
                self.cmd_seq = cmd.seq
                out = (cmd.vx, cmd.vy)
        if out is not None:
            self.pulses += 1
        self.output_v = out if out is not None else (0.0, 0.0)
        return Plan(out)

    def home_done(self, seq: int, error: str = "") -> None:
        self.cmd_seq = max(self.cmd_seq, seq)
        if error:
            self.event("fault", f"homing failed: {error}", seq, reason="fault")
        else:
            self.event("homed", "at the reference mark", seq)

    def limits(self, at_min: tuple[bool, bool], at_max: tuple[bool, bool]) -> None:
        """Say once when a travel limit is reached."""
        lim = (at_min, at_max)
        if lim != self._limits and any(at_min + at_max):
            self.event("limit", f"travel limit reached: at_min={at_min} at_max={at_max}", self.cmd_seq)
        self._limits = lim
