"""The Zenoh quality of service of each of nanoalign's streams.

Zenoh keeps one transmit queue per priority on every link; a publication whose queue has no free
batch is dropped after ``wait_before_drop`` (``CongestionControl.DROP``, the default for
publications) or waits for one (``BLOCK``). At one priority for everything, the stage's camera
frames (380 KB each, 11 MB/s, fragmented into that queue) filled it whenever a client read
slowly, and the states and events published meanwhile stood in the same queue. So:

- commands to the stage: ``REAL_TIME``, sent at once (``express``), and never dropped by the
  sender's own queue (``BLOCK``). The link to the stage carries nothing else of size, so that
  queue is full only when the stage has stopped reading, and the daemon's ``stage_timeout_s``
  and the stage's dead-man act on that long before a blocked send could matter;
- the stage's states and events, the daemon's status and events: ``DATA_HIGH``, in one queue so
  that an event never overtakes the state published before it. ``DROP``: they are published from
  the stage's output thread and the daemon's loop, which must never wait for a reader that has
  stopped; not ``express``: a burst of them shares batches (express gives each message a batch
  of its own, and a burst of events then filled the queue: ``bench/events_under_load.py``);
- camera frames and the simulator's truth (which pairs with them): ``DATA_LOW``, ``DROP``: the
  first to wait, and to go, when a link cannot keep up.
"""

from __future__ import annotations

from typing import Any

import zenoh

_DROP, _BLOCK = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK

COMMAND: dict[str, Any] = {"priority": zenoh.Priority.REAL_TIME, "congestion_control": _BLOCK, "express": True}
STATE: dict[str, Any] = {"priority": zenoh.Priority.DATA_HIGH, "congestion_control": _DROP}
EVENT = STATUS = STATE
FRAME: dict[str, Any] = {"priority": zenoh.Priority.DATA_LOW, "congestion_control": _DROP}
TRUTH = FRAME
