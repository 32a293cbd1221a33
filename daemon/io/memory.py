"""The C allocator's side of the daemon's memory: give freed memory back to the system.

glibc's malloc keeps what the process frees in its arenas (the main heap and one arena per
thread that allocated, up to 8 per core) for reuse; a long-running process whose threads
(Zenoh's, Rerun's, the recorder's, the loop) free memory in one arena and allocate in another
holds on to ever more of it. ``malloc_trim(0)`` returns the free pages of every arena to the
system (``madvise``), keeping what is in use. Elsewhere than glibc it is a no-op.
"""

from __future__ import annotations

import collections
import ctypes
import ctypes.util
import gc
import json
import re
import threading
import time
from pathlib import Path

_libc: ctypes.CDLL | None | bool = False  # False: not looked up yet; None: not glibc


def _glibc() -> ctypes.CDLL | None:
    global _libc
    if _libc is False:
        try:
            lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            lib.malloc_trim.argtypes = [ctypes.c_size_t]
            lib.malloc_trim.restype = ctypes.c_int
            lib.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            lib.mallopt.restype = ctypes.c_int
            _libc = lib
        except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to trim
            _libc = None
    return _libc  # type: ignore[return-value]


_M_ARENA_MAX = -8  # mallopt's parameter number (malloc.h)


def set_arena_max(n: int) -> bool:
    """Limit glibc to ``n`` malloc arenas (0: leave glibc's default); before other threads
    start, or they already have theirs. True when glibc took it."""
    lib = _glibc()
    return bool(n) and lib is not None and bool(lib.mallopt(_M_ARENA_MAX, n))


def malloc_trim() -> bool:
    """Give the free memory of every malloc arena back to the system; True when some was."""
    lib = _glibc()
    return bool(lib.malloc_trim(0)) if lib is not None else False


def rss_mb(pid: int | str = "self") -> float:
    """The resident set size of a process (MB), from /proc; NaN when it cannot be read."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def regions_mb(pid: int | str = "self") -> dict[str, float]:
    """A process's resident memory by kind of mapping (MB), from /proc/PID/smaps: ``heap`` (the
    main arena), ``glibc_arenas`` (the threads' arenas, aligned to their 64 MiB maximum),
    ``rerun_alloc`` (reservations of 1 GiB and more: the allocator in Rerun's bindings),
    ``anon_other`` (Python's object arenas, large arrays, thread stacks), ``shm``, ``files``
    (code and data of the libraries), and their sum ``rss``."""
    out: dict[str, float] = {}
    kind = None
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            m = re.match(r"^([0-9a-f]+)-([0-9a-f]+) \S+ \S+ \S+ \S+\s*(.*)$", line)
            if m:
                a, b, name = int(m.group(1), 16), int(m.group(2), 16), m.group(3)
                if not name:
                    kind = ("rerun_alloc" if b - a >= 512 << 20 else
                            "glibc_arenas" if a % (64 << 20) == 0 and b - a <= 64 << 20 else "anon_other")
                elif name == "[heap]":
                    kind = "heap"
                elif name.startswith("/dev/shm"):
                    kind = "shm"
                else:
                    kind = "other" if name.startswith("[") else "files"
            elif line.startswith("Rss:") and kind is not None:
                out[kind] = out.get(kind, 0.0) + int(line.split()[1]) / 1024.0
    out["rss"] = sum(out.values())
    return {k: round(v, 1) for k, v in sorted(out.items())}


def watch(path: str | Path, every_s: float = 60.0, top: int = 12) -> threading.Thread:
    """A diagnostic thread: every ``every_s`` one JSON line to ``path`` with the RSS by kind of
    mapping, the object counts by type that grew most since the previous line and, when
    ``tracemalloc`` is tracing (``PYTHONTRACEMALLOC=1``), the source lines whose allocations
    grew most. Costly (it walks every object, holding the GIL for tens of ms): for finding a
    leak, not for production. The daemon starts it when ``NANOALIGN_MEMWATCH=FILE`` is set."""
    import tracemalloc

    def counts() -> collections.Counter:
        return collections.Counter(type(o).__qualname__ for o in gc.get_objects())

    def run() -> None:
        t0 = time.monotonic()
        prev_counts = counts()
        prev_snap = tracemalloc.take_snapshot() if tracemalloc.is_tracing() else None
        with open(path, "a") as f:
            while True:
                time.sleep(every_s)
                now = counts()
                grew = (now - prev_counts).most_common(top)
                line: dict = {"t_s": round(time.monotonic() - t0, 1), **regions_mb(),
                              "objects": sum(now.values()), "objects_grew": grew}
                prev_counts = now
                if prev_snap is not None:
                    snap = tracemalloc.take_snapshot()
                    diff = snap.compare_to(prev_snap, "lineno")[:top]
                    line["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / 2**20, 2)
                    line["traced_grew"] = [(str(d.traceback[0]), round(d.size_diff / 1024, 1), d.count_diff)
                                           for d in diff]
                    prev_snap = snap
                f.write(json.dumps(line) + "\n")
                f.flush()

    th = threading.Thread(target=run, name="memory-watch", daemon=True)
    th.start()
    return th


class Trimmer:
    """``malloc_trim`` every ``every_s`` seconds (0 = never), from the caller's thread when it
    calls ``maybe(now)``; ``trims`` and ``last_ms`` (the last trim's duration) for the status."""

    def __init__(self, every_s: float, clock=time.monotonic):
        self.every_s, self.clock = every_s, clock
        self.trims = 0
        self.last_ms = 0.0
        self.max_ms = 0.0
        self._next = clock() + every_s

    def maybe(self, now_s: float) -> bool:
        if self.every_s <= 0 or now_s < self._next:
            return False
        a = self.clock()
        malloc_trim()
        self.last_ms = (self.clock() - a) * 1e3
        self.max_ms = max(self.max_ms, self.last_ms)
        self.trims += 1
        self._next = now_s + self.every_s
        return True


__all__ = ["Trimmer", "malloc_trim", "regions_mb", "rss_mb", "set_arena_max", "watch"]
