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


@contextmanager
def _kernel_cache_lock() -> Iterator[None]:
    """An exclusive ``flock`` on ``daemon/vision/__pycache__/nanoalign-warm.lock`` (where numba
    keeps the kernels' cache), held while the block runs; without a writable ``__pycache__``
    (numba then caches per user), no lock: each process compiles or loads on its own."""
    from daemon.vision import _kernels

    cache = Path(_kernels.__file__).resolve().parent / "__pycache__"
    try:
        cache.mkdir(exist_ok=True)
        fd = os.open(cache / "nanoalign-warm.lock", os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # released when the file is closed, or the process ends
        yield
    finally:
        os.close(fd)


@pytest.fixture(scope="session", autouse=True)
def compiled_vision_kernels() -> Iterator[None]:
    """The compiled vision kernels in their on-disk cache before any test (a fresh checkout
    compiles them once here, ~40 s on 2 cores), for this process's tests. The processes the
    tests start run vision on numpy (``NANOALIGN_NO_JIT=1``, inherited): loading the kernels
    costs a daemon 1-4 s of start-up on this machine, and the two paths agree to 1e-6 px
    (tests/unit/test_vision_kernels.py); tests/system/test_compiled_vision.py runs a daemon on
    the compiled kernels end to end.

    The suite runs in parallel workers (pytest-xdist, pyproject.toml): each worker warms the
    kernels under one file lock beside the cache, so that on a fresh checkout one worker compiles
    them while the other waits and then loads them from the cache (never two compiles at once
    of the same kernels, each on half the machine)."""
    from daemon.vision.warmup import warm

    with _kernel_cache_lock():
        warm()
    before = os.environ.get("NANOALIGN_NO_JIT")
    os.environ["NANOALIGN_NO_JIT"] = "1"
    yield
    if before is None:
        os.environ.pop("NANOALIGN_NO_JIT", None)
    else:
        os.environ["NANOALIGN_NO_JIT"] = before
