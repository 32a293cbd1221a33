"""Where the daemon keeps its calibration: the state directory, as absolute paths."""

from __future__ import annotations

from pathlib import Path

from daemon.io.daemon_config import load_daemon_config, resolve_state_paths, state_directory


def test_systemd_state_directory_first_then_xdg_then_home(tmp_path: Path) -> None:
    cfg, _ = load_daemon_config(None, {"station": "bench2"})
    assert state_directory(cfg, {"STATE_DIRECTORY": f"{tmp_path}/a:{tmp_path}/b"}) == tmp_path / "a"
    assert state_directory(cfg, {"XDG_STATE_HOME": str(tmp_path)}) == tmp_path / "nanoalign" / "bench2"
    assert state_directory(cfg, {}) == Path.home() / ".local" / "state" / "nanoalign" / "bench2"
    explicit, _ = load_daemon_config(None, {"calibration": {"state_dir": str(tmp_path / "s")}})
    assert state_directory(explicit, {"STATE_DIRECTORY": "/elsewhere"}) == tmp_path / "s"


def test_relative_names_go_to_the_state_directory_absolute_ones_stay(tmp_path: Path) -> None:
    cfg, _ = load_daemon_config(None, {"calibration": {"characterization_file": str(tmp_path / "c.json")}})
    out = resolve_state_paths(cfg, {"STATE_DIRECTORY": str(tmp_path / "state")})
    assert (tmp_path / "state").is_dir()
    assert out.calibration.matrix_file == str(tmp_path / "state" / "nanoalign-matrix.json")
    assert out.calibration.characterization_file == str(tmp_path / "c.json")
    assert out.calibration.state_dir == str(tmp_path / "state")
    empty, _ = load_daemon_config(None, {"calibration": {"matrix_file": ""}})
    assert resolve_state_paths(empty, {"STATE_DIRECTORY": str(tmp_path)}).calibration.matrix_file == ""
