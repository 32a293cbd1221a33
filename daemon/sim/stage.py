"""The simulated two-axis piezo stage with linear scales and a camera, in lock-step.

Physics per axis, for one pulse of the paper's driving time (10 ms on, 20 ms off) at drive
voltage v in [-1, 1] (the paper's low-level drive units):

- |v| below the smallest characterised voltage of that direction: no motion (dead band);
- otherwise the motor may stall (friction): probability ``stall_probability`` at the smallest
  voltage, falling as exp(-(|v| - v_min) / stall_falloff_v) above it;
- if it moves, the displacement is Normal(mean(v), sd(v)) times a slowly drifting gain, with
  mean and SD linearly interpolated in the characterised profile (default: the paper's Table 1,
  both directions, asymmetry included);
- the position is held inside the travel; touching an end sets that limit flag.

The linear scale reports integer counts of ``um_per_count`` (20 nm) from its reference mark,
with a configurable grid phase and optional Gaussian noise. The stage reports what real hardware
reports (counts, limit flags, homed flag, sequence, time) and nothing more; ``truth()`` is the
simulator's ground truth, for benchmarks and tests only.

One seed fixes everything: the same seed and the same calls give the same trajectory and the
same frames, bit for bit. Axis motion, encoder noise and camera noise draw from independent
child generators, so rendering a frame never changes the stage's trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daemon import paper
from daemon.errors import ConfigError, StageError
from daemon.io.config import ZenohConfig, read_toml
from daemon.schema import check_rules, load_section, merge, rule
from daemon.stage.config import ServerConfig
from daemon.sim.camera import Camera, CameraConfig, FrameTruth

AXES = ("x", "y")


def _paper_profile(axis: str) -> tuple[tuple[float, float, float], ...]:
    return tuple((v, m, s) for v, (m, s) in sorted(paper.TABLE1[axis].items()))


@dataclass(frozen=True)
class AxisConfig:
    """One piezo axis. ``profile`` rows are (voltage, mean step µm, SD µm) per 30 ms pulse."""

    profile: tuple[tuple[float, float, float], ...] = ()
    #: stall chance at the smallest characterised |v| of each direction
    stall_probability: float = rule(0.2, min=0.0, max=1.0)
    #: e-folding voltage of the stall chance above the smallest |v|
    stall_falloff_v: float = rule(0.1, gt=0.0)
    #: deterministic change of the step gain per pulse (fraction), e.g. wear
    drift_rate_per_pulse: float = rule(0.0, min=-0.01, max=0.01)
    #: random-walk SD of the log step gain per pulse, e.g. temperature
    drift_sd_per_pulse: float = rule(0.0, min=0.0, max=0.05)
    #: travel limits (µm from the scale reference)
    travel_um: tuple[float, float] = (-75_000.0, 75_000.0)

    def __post_init__(self) -> None:
        check_rules(self, "stage.<axis>")
        rows = self.profile
        if not rows:
            raise ValueError("profile: expected at least one row per direction")
        volts = [r[0] for r in rows]
        if any(len(r) != 3 or not all(math.isfinite(float(x)) for x in r) for r in rows):
            raise ValueError(f"profile = {rows!r}: expected rows of 3 finite numbers [v, mean_um, sd_um]")
        if volts != sorted(volts) or len(set(volts)) != len(volts):
            raise ValueError(f"profile voltages {volts!r}: expected strictly increasing")
        if any(abs(v) > 1.0 or v == 0.0 for v in volts):
            raise ValueError(f"profile voltages {volts!r}: expected non-zero values within [-1, 1]")
        if any(r[2] < 0 for r in rows):
            raise ValueError(f"profile = {rows!r}: expected SD >= 0")
        if not any(v > 0 for v in volts) or not any(v < 0 for v in volts):
            raise ValueError(f"profile voltages {volts!r}: expected both directions")
        if any(math.copysign(1.0, r[1]) != math.copysign(1.0, r[0]) for r in rows if r[1] != 0):
            raise ValueError(f"profile = {rows!r}: a mean step moves against its voltage's sign")
        lo, hi = self.travel_um
        if not lo < hi:
            raise ValueError(f"travel_um = {self.travel_um!r}: expected [min, max] with min < max")


@dataclass(frozen=True)
class StageConfig:
    x: AxisConfig
    y: AxisConfig
    um_per_count: float = rule(paper.ENCODER_UM_PER_COUNT, gt=0.0, max=10.0)
    #: grid phase of each scale, in counts [0, 1): counts = floor(position / q + phase)
    encoder_phase: tuple[float, float] = rule((0.5, 0.5), min=0.0, max=0.999999)
    encoder_noise_um: float = rule(0.0, min=0.0, max=1.0)
    start_um: tuple[float, float] = (0.0, 0.0)
    pulse_period_s: float = rule(paper.PULSE_PERIOD_S, gt=0.0, max=1.0)
    pulse_on_s: float = rule(paper.PULSE_ON_S, gt=0.0, max=1.0)

    def __post_init__(self) -> None:
        check_rules(self, "stage")


@dataclass(frozen=True)
class SimConfig:
    stage: StageConfig
    station: str = rule("sim1")
    seed: int = rule(0, min=0)
    camera: CameraConfig = CameraConfig()
    process: ServerConfig = ServerConfig()  # the stage server's [process] section
    #: listens where the daemon connects by default (configs/daemon.toml), loopback only
    zenoh: ZenohConfig = ZenohConfig(listen=("tcp/127.0.0.1:7447",))

    def __post_init__(self) -> None:
        check_rules(self, "")
        if not self.station or any(ch in self.station for ch in "/*$?#@ "):
            raise ValueError(f"station = {self.station!r}: expected a non-empty name without / * $ ? # @ or spaces")


_DEFAULTS: dict[str, Any] = {
    "stage": {
        "x": {"profile": "paper", "travel_um": [-paper.TRAVEL_UM["x"] / 2, paper.TRAVEL_UM["x"] / 2]},
        "y": {"profile": "paper", "travel_um": [-paper.TRAVEL_UM["y"] / 2, paper.TRAVEL_UM["y"] / 2]},
    },
}


def _resolve_profiles(raw: dict[str, Any]) -> dict[str, Any]:
    stage = dict(raw.get("stage", {}))
    for axis in AXES:
        ax = dict(stage.get(axis, {}))
        prof = ax.get("profile", "paper")
        if prof == "paper":
            ax["profile"] = _paper_profile(axis)
        elif isinstance(prof, str):
            raise ConfigError(f"stage.{axis}.profile = {prof!r}: expected 'paper' or an array of [v, mean_um, sd_um]")
        else:
            if not isinstance(prof, (list, tuple)) or not all(isinstance(r, (list, tuple)) for r in prof):
                raise ConfigError(f"stage.{axis}.profile = {prof!r}: expected 'paper' or an array of [v, mean_um, sd_um]")
            try:
                ax["profile"] = tuple(tuple(float(x) for x in r) for r in prof)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"stage.{axis}.profile = {prof!r}: expected numbers") from exc
        stage[axis] = ax
    out = dict(raw)
    out["stage"] = stage
    return out


def load_sim_config(source: SimConfig | Mapping[str, Any] | str | Path | None = None) -> SimConfig:
    """Load a SimConfig from a TOML path, a mapping of overrides, or None (all defaults)."""
    if isinstance(source, SimConfig):
        return source
    if source is None:
        raw: Mapping[str, Any] = {}
    elif isinstance(source, (str, Path)):
        raw = read_toml(source)
    elif isinstance(source, Mapping):
        raw = source
    else:
        raise ConfigError(f"config = {source!r}: expected a path, a mapping or None")
    from daemon.stage.config import sim_view  # a station file also names its drivers

    merged = _resolve_profiles(merge(_DEFAULTS, sim_view(raw)))
    return load_section(SimConfig, merged)


@dataclass(frozen=True)
class StageReading:
    """What the stage reports: encoder counts (20 nm) from the reference mark, flags, time."""

    seq: int
    t_s: float
    counts: tuple[int, int]
    at_min: tuple[bool, bool]
    at_max: tuple[bool, bool]
    homed: bool


@dataclass(frozen=True)
class StageTruth:
    """Ground truth (simulator only): true position (µm from the reference) and mark centre (px)."""

    t_s: float
    position_um: tuple[float, float]
    mark_center_px: tuple[float, float]


class _Axis:
    """One axis' motion model; state is the true position and the step gain."""

    def __init__(self, cfg: AxisConfig, position_um: float, rng: np.random.Generator):
        self.cfg = cfg
        self.position_um = float(position_um)
        self.gain = 1.0
        self._rng = rng
        rows = np.asarray(cfg.profile, dtype=float)
        self._v = rows[:, 0]
        self._mean = rows[:, 1]
        self._sd = rows[:, 2]
        self.v_min_pos = float(self._v[self._v > 0].min())
        self.v_min_neg = float(self._v[self._v < 0].max())

    def step_stats(self, v: float) -> tuple[float, float, float]:
        """(mean µm, SD µm, stall probability) of one pulse at v, before drift."""
        if v >= 0:
            vmin, sel = self.v_min_pos, self._v > 0
        else:
            vmin, sel = self.v_min_neg, self._v < 0
        if abs(v) < abs(vmin) or v == 0.0:
            return 0.0, 0.0, 1.0
        vs, ms, ss = self._v[sel], self._mean[sel], self._sd[sel]
        mean = float(np.interp(v, vs, ms))
        sd = float(np.interp(v, vs, ss))
        p = self.cfg.stall_probability * math.exp(-(abs(v) - abs(vmin)) / self.cfg.stall_falloff_v)
        return mean, sd, p

    def pulse(self, v: float) -> None:
        mean, sd, p_stall = self.step_stats(v)
        # Always draw the same number of variates so that a trajectory does not shift
        # when a stall or dead band changes one pulse's outcome.
        u, z, zg = self._rng.random(), self._rng.standard_normal(), self._rng.standard_normal()
        cfg = self.cfg
        self.gain *= math.exp(cfg.drift_rate_per_pulse + cfg.drift_sd_per_pulse * zg)
        if mean == 0.0 or u < p_stall:
            return
        step = self.gain * (mean + sd * z)
        lo, hi = cfg.travel_um
        self.position_um = min(max(self.position_um + step, lo), hi)

    @property
    def at_min(self) -> bool:
        return self.position_um <= self.cfg.travel_um[0]

    @property
    def at_max(self) -> bool:
        return self.position_um >= self.cfg.travel_um[1]


class SimulatedStage:
    """Two piezo axes, two linear scales and a camera, stepped one pulse at a time (no clock).

    Use ``SimulatedStage.from_config(config, seed=...)``. ``pulse(vx, vy)`` applies one pulse of
    the driving time and returns the new reading; ``read()`` returns the reading; ``frame()``
    renders the camera; ``truth()`` is ground truth for benchmarks and tests.
    """

    def __init__(self, config: SimConfig, seed: int | None = None):
        self.config = config
        self.seed = config.seed if seed is None else int(seed)
        root = np.random.SeedSequence(self.seed)
        sx, sy, se, sc = root.spawn(4)
        st = config.stage
        self._axes = (
            _Axis(st.x, st.start_um[0], np.random.default_rng(sx)),
            _Axis(st.y, st.start_um[1], np.random.default_rng(sy)),
        )
        self._enc_rng = np.random.default_rng(se)
        self.camera = Camera(config.camera, np.random.default_rng(sc))
        self._seq = 0
        self._t_s = 0.0
        self._homed = False
        self._reading = self._make_reading()

    @classmethod
    def from_config(
        cls, config: SimConfig | Mapping[str, Any] | str | Path | None = None, seed: int | None = None
    ) -> "SimulatedStage":
        """Build from a SimConfig, a TOML path, a mapping of overrides or None (defaults)."""
        return cls(load_sim_config(config), seed=seed)

    # -- what hardware does -------------------------------------------------------------
    @property
    def um_per_count(self) -> float:
        return self.config.stage.um_per_count

    def read(self) -> StageReading:
        return self._reading

    def pulse(self, vx: float, vy: float) -> StageReading:
        """Apply one pulse (on-time ``pulse_on_s``, then off to the end of ``pulse_period_s``)."""
        return self.drive(vx, vy, quanta=1, duration_s=self.config.stage.pulse_period_s)

    def drive(self, vx: float, vy: float, quanta: int = 1, duration_s: float | None = None) -> StageReading:
        """Drive both axes for ``quanta`` on-time quanta (each one pulse's on-time).

        Each quantum moves an axis by one draw of its step distribution: a continuous drive of
        n x 10 ms moves like n back-to-back pulses. ``duration_s`` is the time that passes
        (default: quanta x pulse period).
        """
        for name, v in (("vx", vx), ("vy", vy)):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise StageError(f"{name} = {v!r}: expected a finite drive voltage")
            if abs(v) > 1.0:
                raise StageError(f"{name} = {v!r}: expected a drive voltage within [-1.0, 1.0]")
        if not isinstance(quanta, int) or quanta < 0:
            raise StageError(f"quanta = {quanta!r}: expected a non-negative integer")
        for _ in range(quanta):
            self._axes[0].pulse(float(vx))
            self._axes[1].pulse(float(vy))
        self._t_s += self.config.stage.pulse_period_s * quanta if duration_s is None else float(duration_s)
        self._seq += 1
        self._reading = self._make_reading()
        return self._reading

    def wait(self, duration_s: float) -> StageReading:
        """Let time pass at 0 V (no motion); a new reading is taken."""
        return self.drive(0.0, 0.0, quanta=0, duration_s=duration_s)

    def home(self) -> StageReading:
        """Go to the scale's reference mark and set the homed flag.

        The reference is found to within one count, as a real index search would.
        """
        q = self.um_per_count
        for ax in self._axes:
            ax.position_um = float(self._enc_rng.uniform(-0.5, 0.5) * q)
        self._homed = True
        self._seq += 1
        self._reading = self._make_reading()
        return self._reading

    def frame(self) -> tuple[np.ndarray, FrameTruth]:
        """Render the camera now: (image (height, width) uint8, FrameTruth)."""
        return self.camera.render(self.camera.center_px_for(self.position_um))

    # -- simulator only -------------------------------------------------------------------
    @property
    def position_um(self) -> tuple[float, float]:
        return (self._axes[0].position_um, self._axes[1].position_um)

    def truth(self) -> StageTruth:
        """Ground truth (benchmarks and tests only)."""
        p = self.position_um
        return StageTruth(t_s=self._t_s, position_um=p, mark_center_px=self.camera.center_px_for(p))

    def set_true_position(self, x_um: float, y_um: float) -> StageReading:
        """Teleport (benchmark/test set-up only): place the stage and take a new reading."""
        for ax, v in zip(self._axes, (x_um, y_um)):
            lo, hi = ax.cfg.travel_um
            if not (math.isfinite(v) and lo <= v <= hi):
                raise StageError(f"position {v!r} µm: outside travel [{lo}, {hi}]")
            ax.position_um = float(v)
        self._seq += 1
        self._reading = self._make_reading()
        return self._reading

    def step_stats(self, axis: int, v: float) -> tuple[float, float, float]:
        """Configured (mean µm, SD µm, stall probability) of one pulse at v on axis 0 (x) / 1 (y)."""
        return self._axes[axis].step_stats(v)

    def _make_reading(self) -> StageReading:
        st = self.config.stage
        q = st.um_per_count
        counts = []
        for ax, phase in zip(self._axes, st.encoder_phase):
            noise = self._enc_rng.normal(0.0, st.encoder_noise_um) if st.encoder_noise_um > 0 else 0.0
            counts.append(math.floor((ax.position_um + noise) / q + phase))
        a0, a1 = self._axes
        return StageReading(
            seq=self._seq,
            t_s=self._t_s,
            counts=(counts[0], counts[1]),
            at_min=(a0.at_min, a1.at_min),
            at_max=(a0.at_max, a1.at_max),
            homed=self._homed,
        )
