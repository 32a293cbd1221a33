"""Unit-test fixtures: every unit test may run vision in this process, on the compiled kernels."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _compiled_kernels(compiled_vision_kernels) -> None:
    """The compiled vision kernels loaded (compiled once on a fresh checkout) before the test."""
