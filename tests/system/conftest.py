"""System fixtures: a real stage process on a free loopback port and a Zenoh client session."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from daemon.io.processes import end_process, spawn_stage, wait_listening
from daemon.io.config import ZenohConfig
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import free_port, open_session


@pytest.fixture()
def stage_proc() -> Iterator[tuple[object, int]]:
    port = free_port()
    proc = spawn_stage(None, port, station="t1", seed=3)
    try:
        # its session listens by then: a client connects at once, not on Zenoh's retry a second later
        wait_listening(proc, 30.0)
        yield proc, port
    finally:
        end_process(proc)


@pytest.fixture()
def client(stage_proc) -> Iterator[StageClient]:
    _, port = stage_proc
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    c = StageClient(session, "t1", subscribe_truth=True)
    try:
        c.wait_alive(timeout_s=30.0)
        yield c
    finally:
        c.close()
        session.close()
