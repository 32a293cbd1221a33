"""Fixtures shared by the unit and system tests."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

RERUN = str(Path(sys.executable).with_name("rerun"))


def pytest_configure(config: pytest.Config) -> None:
    """Byte-compile the package once, before any worker starts (pytest-xdist's controller, or the
    one process of a serial run): the suite starts some 150 Python processes (stages, daemons,
    the CLI), and where ``PYTHONDONTWRITEBYTECODE`` is set (as on CI's machines) each of them
    would compile the package's sources again (about 0.1 s of CPU a daemon). Files whose
    bytecode is up to date are skipped; a read-only checkout is left as it is."""
    if hasattr(config, "workerinput"):  # a pytest-xdist worker: the controller did it
        return
    import compileall
    import importlib.util

    spec = importlib.util.find_spec("daemon")
    if spec is not None and spec.submodule_search_locations:
        compileall.compile_dir(spec.submodule_search_locations[0], quiet=2)
    _start_kernel_warmer()


#: the process compiling (or loading) the vision kernels beside the first tests (controller only)
_WARMER: subprocess.Popen | None = None


def _start_kernel_warmer() -> None:
    """Compile (or load) the vision kernels in a process of their own, holding the cache's lock,
    while the first tests run: those need no kernels in their own process (see
    ``pytest_collection_modifyitems``), and ``compiled_vision_kernels`` waits for the lock and
    then loads them from the cache. On a fresh checkout (CI's every run) the ~35 s compile then
    overlaps the system tests instead of holding the workers. The lock is taken here and handed
    to the child (``flock`` belongs to the open file, shared with the child, and goes when the
    child ends), so that no worker can take it first; held by another run, nothing is started."""
    global _WARMER
    fd = _open_kernel_lock()
    if fd is None:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # another run of this checkout compiles: the workers wait for it instead
        os.close(fd)
        return
    try:
        _WARMER = subprocess.Popen([sys.executable, "-c", "from daemon.vision.warmup import warm; warm()"],
                                   pass_fds=(fd,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
    finally:
        os.close(fd)  # the child's copy holds the lock now


def pytest_unconfigure(config: pytest.Config) -> None:
    """The kernel warmer ended by its PID if it is still running (an interrupted run)."""
    if _WARMER is not None and _WARMER.poll() is None:
        _WARMER.terminate()
        try:
            _WARMER.wait(10)
        except subprocess.TimeoutExpired:
            _WARMER.kill()
            _WARMER.wait(10)


@pytest.fixture(scope="session")
def rerun_cli_env(tmp_path_factory) -> dict[str, str]:
    """Environment for the rerun CLI: its own config dir with analytics switched off.

    The CLI (not the SDK) starts Rerun's usage analytics, which read ``analytics.json`` from
    the XDG config dir; with it disabled nothing is sent.
    """
    root = tmp_path_factory.mktemp("rerun-home")
    env = dict(os.environ, XDG_CONFIG_HOME=str(root / "config"), XDG_DATA_HOME=str(root / "data"))
    subprocess.run([RERUN, "analytics", "disable"], env=env, check=True, capture_output=True, timeout=60)
    cfg = json.loads((root / "config" / "rerun" / "analytics.json").read_text())
    assert cfg["analytics_enabled"] is False
    return env


@pytest.fixture()
def verify_rrd(rerun_cli_env) -> Callable[[str | Path], None]:
    """``verify_rrd(path)``: `rerun rrd verify` passes (the file is complete, footer included)."""

    def verify(path: str | Path) -> None:
        out = subprocess.run([RERUN, "rrd", "verify", str(path)], env=rerun_cli_env, capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, out.stdout + out.stderr

    return verify


def _open_kernel_lock() -> int | None:
    """A descriptor of ``daemon/vision/__pycache__/nanoalign-warm.lock``, beside numba's cache of
    the kernels; None without a writable ``__pycache__`` (numba then caches per user)."""
    import importlib.util

    spec = importlib.util.find_spec("daemon")
    if spec is None or not spec.submodule_search_locations:
        return None
    cache = Path(spec.submodule_search_locations[0]).resolve() / "vision" / "__pycache__"
    try:
        cache.mkdir(exist_ok=True)
        return os.open(cache / "nanoalign-warm.lock", os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return None


@contextmanager
def _kernel_cache_lock(timeout_s: float = 600.0) -> Iterator[None]:
    """The cache's lock held while the block runs (an exclusive ``flock``, waited for with a
    deadline: past it, or without a lock file, the block runs anyway and compiles or loads on
    its own, which is slower but as correct)."""
    import time

    fd = _open_kernel_lock()
    if fd is None:
        yield
        return
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.05)  # a lock, not an event: flock has no wait with a deadline
        yield
    finally:
        os.close(fd)  # releases the lock


@pytest.fixture(scope="session")
def compiled_vision_kernels() -> None:
    """The compiled vision kernels in their on-disk cache, for the tests that run vision in this
    process or start a daemon on the compiled kernels: every test under tests/unit
    (tests/unit/conftest.py) and the system modules that ask for it (``usefixtures``). A fresh
    checkout compiles them once (~35 s of one core), in the warmer process started at
    configuration while the first tests run; this waits for the cache's lock (the warmer's until
    it is done), then loads them (compiles them itself if no warmer could start: never two
    compiles of the same kernels at once within a run)."""
    from daemon.vision.warmup import warm

    with _kernel_cache_lock():
        warm()


@pytest.fixture(scope="session", autouse=True)
def processes_run_vision_on_numpy() -> Iterator[None]:
    """The processes the tests start run vision on numpy (``NANOALIGN_NO_JIT=1``, inherited):
    loading the kernels costs a daemon 1-4 s of start-up on this machine, and the two paths
    agree to 1e-6 px (tests/unit/test_vision_kernels.py); tests/system/test_compiled_vision.py
    runs a daemon on the compiled kernels end to end. This process keeps them: whether it uses
    them was settled when ``daemon.vision._kernels`` was imported, before the variable is set."""
    from daemon.vision import _kernels  # noqa: F401 - imported (ENABLED decided) before the variable

    before = os.environ.get("NANOALIGN_NO_JIT")
    os.environ["NANOALIGN_NO_JIT"] = "1"
    yield
    if before is None:
        os.environ.pop("NANOALIGN_NO_JIT", None)
    else:
        os.environ["NANOALIGN_NO_JIT"] = before


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests that need no compiled kernels in their own process first (most system tests),
    then the rest, each module's tests together and in their order (a stable sort on a key that
    is the same for a whole module). Under pytest-xdist (``--dist loadscope``, modules handed out
    in this order) a fresh checkout's one compile of the kernels then overlaps the other worker's
    system tests instead of holding both workers, and the many short unit modules come last,
    where they even out the two workers' ends."""
    items.sort(key=lambda item: "compiled_vision_kernels" in item.fixturenames)
