"""An earlier revision's code beside this one, for benchmarks that run both in the same minutes.

    with revision_tree("a6e9b4e") as tree:
        spawn_daemon(..., env={"PYTHONPATH": str(tree)})   # that revision's daemon

A detached git worktree of the revision in a temporary directory (its ``daemon/`` first on a
child's ``PYTHONPATH``), removed afterwards.
"""

from __future__ import annotations

import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextmanager
def revision_tree(rev: str, prefix: str = "nanoalign-before-") -> Iterator[Path]:
    tree = Path(tempfile.mkdtemp(prefix=prefix)) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(tree), rev], check=True)
    try:
        yield tree
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
