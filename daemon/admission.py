"""Operator requests in: validated and refused at once, or queued for the loop's next tick.

Requests arrive on the endpoint's thread; the loop takes them at the start of its tick. What is
refused is refused *now*, with the reason, and changes nothing: a malformed body, a request the
mode does not allow (the mode machine's table), a second start while one is queued, a full
queue (the new request is refused, nothing queued is ever dropped), an align without a matrix,
a target outside the image or too near its edge for the mark, a start while the stage is down.

``stop`` is safety, not a queued request: it commands 0 V on the spot, before its body is even
read, and until the loop has taken it no pulse leaves (``stopping``). Whatever its body, it is
never refused: an optional ``{"reason": ...}`` is kept, anything else ignored and said so
(``Request.ignored``).
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from typing import Any, Protocol

from daemon import paper
from daemon.errors import NanoalignError
from daemon.io.messages import START_OPS, Request, parse_request
from daemon.procedures import PROCEDURE_MODE, ModeMachine

MAX_QUEUED_REQUESTS = 64


class View(Protocol):
    """What admission reads of the daemon (``daemon.loop.Daemon``)."""

    modes: ModeMachine
    matrix: Any
    target_px: tuple[float, float] | None
    stage: Any  # .alive, .frame, .stop()

    @property
    def mark(self) -> Any: ...  # the newest vision result, or None


class Admission:
    def __init__(self, view: View, max_queued: int = MAX_QUEUED_REQUESTS):
        self._view = view
        self._max = max_queued
        self._queue: collections.deque[Request] = collections.deque()
        self.lock = threading.Lock()  # held by the loop while it sends a command, so stop wins
        self._last_id = 0
        self.stopping = False  # a stop arrived: no pulse may leave until the tick has taken it
        self.taken: list[Request] = []  # what the last tick took (the recording keeps it for replay)
        self.on_queued: Callable[[], None] | None = None  # told of each queued request (the loop's early wake)

    def submit(self, op: str, payload: bytes = b"", who: str = "") -> Request:
        """Validate and queue a request, or raise NanoalignError saying why not."""
        with self.lock:
            if op == "stop":  # safety first: 0 V before a byte of its body is read
                self.stopping = True
                self._view.stage.stop()
            req = parse_request(op, payload, self._last_id + 1, who)  # a stop is never refused
            if req.op != "stop":
                self._check(req)
            self._last_id = req.id
            self._queue.append(req)
        if self.on_queued is not None:
            self.on_queued()
        return req

    def waiting(self) -> bool:
        """Whether requests wait for the next tick."""
        return bool(self._queue)

    def take(self) -> list[Request]:
        """Every request queued since the last call, in order (the loop's tick)."""
        with self.lock:
            self.taken, self._queue = list(self._queue), collections.deque()
            self.stopping = False
            return self.taken

    def _check(self, req: Request) -> None:
        v = self._view
        if len(self._queue) >= self._max:
            raise NanoalignError(f"request queue full ({self._max} waiting): try again")
        starting = next((r for r in self._queue if r.op in START_OPS), None)
        if req.op in START_OPS and starting is not None:
            raise NanoalignError(f"busy: request {starting.id} ({starting.op}) starts at the next tick; "
                                 f"send stop first")
        if req.op in PROCEDURE_MODE or req.op in ("target", "reset"):
            why = v.modes.refusal(req.op)
            if why is not None:
                raise NanoalignError(why)
        if req.op in START_OPS and not v.stage.alive:
            raise NanoalignError("the stage is not up (no liveliness token): start it first")
        if req.op == "align" and v.matrix is None:
            raise NanoalignError("no characteristic matrix: run identify first")
        if req.op == "align" and req.target_px is None and v.target_px is None:
            raise NanoalignError("no target point yet (no camera frame seen): give target_px")
        if req.target_px is not None:
            self._check_target(req.target_px)

    def _check_target(self, target_px: tuple[float, float]) -> None:
        w, h = image_size(self._view.stage.frame)
        x, y = target_px
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            raise NanoalignError(f"target_px = [{x}, {y}]: outside the {w}x{h} image")
        m = self._view.mark
        r = m.radius_px if m is not None and m.found and math.isfinite(m.radius_px) else 0.0
        if not (r <= x <= w - 1 - r and r <= y <= h - 1 - r):
            raise NanoalignError(f"target_px = [{x}, {y}]: the mark (radius {r:.0f} px) would leave the "
                                 f"{w}x{h} image; keep the target at least {r:.0f} px from its edges")


def image_size(frame: Any) -> tuple[int, int]:
    """(width, height) px of the newest frame, or the paper's camera before the first one."""
    if frame is None:
        return (paper.CAMERA_WIDTH_PX, paper.CAMERA_HEIGHT_PX)
    return (frame.image.shape[1], frame.image.shape[0])


__all__ = ["Admission", "MAX_QUEUED_REQUESTS", "View", "image_size"]
