"""SKELETON — NOT TESTED ON HARDWARE: a motion driver for two piezo amplifiers on analog outputs
with the linear scales on counter inputs (a National Instruments DAQ through ``nidaqmx``).

It refuses to start (``open`` raises DriverError) until a builder has filled it in for their
controller and checked it with ``nanoalign conformance``. It shows exactly what a motion driver
is: five methods, no protocol. The stage server does the rest (validation, order, time-to-live,
dead-man, ownership, queue, states, events). See docs/drivers.md.

Options (``[motion]`` in the station TOML, besides ``driver = "analog"``):

    device = "Dev1"
    ao = ["Dev1/ao0", "Dev1/ao1"]         # amplifier inputs, x and y
    volts_per_unit = 10.0                 # analog volts for 1.0 drive unit (the paper's ±1.0 V)
    ci = ["Dev1/ctr0", "Dev1/ctr1"]       # quadrature encoder counters, x and y (A/B/Z inputs)
    um_per_count = 0.02                   # scale resolution
    limits_di = ["Dev1/port0/line0:3"]    # x min, x max, y min, y max (active high)
    quantum_s = 0.010                     # on-time quantum = the server's output tick
    travel_um = [[-75000, 75000], [-50000, 50000]]
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from daemon.stage.drivers import DriverError, MotionDriver, MotionInfo, MotionReading

SKELETON = True  # a builder who has completed and verified this driver sets it to False


class AnalogMotion(MotionDriver):
    def __init__(self, options: Mapping[str, Any]):
        self.o = dict(options)
        self._homed = False

    def open(self) -> MotionInfo:
        if SKELETON:
            raise DriverError(
                'motion.driver = "analog" is a skeleton that has never run on hardware: copy '
                "daemon/stage/analog_motion.py, complete it for your controller, set SKELETON = False, "
                "and check the station with `nanoalign conformance` before aligning anything (docs/drivers.md)")
        import nidaqmx  # noqa: F401  (pip install nidaqmx; NI-DAQmx installed on the machine)
        from nidaqmx.constants import AcquisitionType, EncoderType

        # Analog outputs: a finite, hardware-timed task per drive() call, so the DAQ itself returns
        # the amplifiers to 0 V after on_s even if this process hangs.
        self.ao = nidaqmx.Task()
        for ch in self.o["ao"]:
            self.ao.ao_channels.add_ao_voltage_chan(ch, min_val=-10.0, max_val=10.0)
        self._rate_hz = 10_000.0
        self.ao.timing.cfg_samp_clk_timing(self._rate_hz, sample_mode=AcquisitionType.FINITE)
        # Counters: X4 quadrature decoding, Z (index) resets the count when homing.
        self.ci = []
        for ch in self.o["ci"]:
            t = nidaqmx.Task()
            t.ci_channels.add_ci_ang_encoder_chan(ch, decoding_type=EncoderType.X_4)
            t.start()
            self.ci.append(t)
        self.di = nidaqmx.Task()
        for line in self.o.get("limits_di", []):
            self.di.di_channels.add_di_chan(line)
        self.zero()
        travel = self.o.get("travel_um", [[-1e9, 1e9], [-1e9, 1e9]])
        return MotionInfo(kind="hardware", model=f"NI-DAQmx {self.o.get('device', '')} analog + counters",
                          um_per_count=float(self.o["um_per_count"]), quantum_s=float(self.o.get("quantum_s", 0.010)),
                          travel_um=(tuple(travel[0]), tuple(travel[1])))

    def drive(self, vx: float, vy: float, on_s: float) -> None:
        import numpy as np

        k = float(self.o.get("volts_per_unit", 10.0))
        n = max(2, int(round(on_s * self._rate_hz)))
        wave = np.zeros((2, n + 1))
        wave[0, :n], wave[1, :n] = vx * k, vy * k  # the last sample is 0 V: the DAQ ends at 0 V
        self.ao.stop()
        self.ao.timing.samp_quant_samp_per_chan = n + 1
        self.ao.write(wave, auto_start=True)  # returns at once; the DAQ clocks the pulse out

    def zero(self) -> None:
        self.ao.stop()
        self.ao.timing.samp_quant_samp_per_chan = 2
        self.ao.write([[0.0, 0.0], [0.0, 0.0]], auto_start=True)

    def read(self) -> MotionReading:
        counts = tuple(int(t.read()) for t in self.ci)  # the counter's raw count since the index
        lim = self.di.read() if self.o.get("limits_di") else [False] * 4
        return MotionReading(counts=(counts[0], counts[1]), at_min=(bool(lim[0]), bool(lim[2])),
                             at_max=(bool(lim[1]), bool(lim[3])), homed=self._homed)

    def home(self) -> None:
        # Drive each axis slowly towards its index mark (Z), with a timeout, re-arming the counter
        # to reset on Z; then self._homed = True. Controller-specific: left to the builder.
        raise DriverError("home: not written for this controller yet")

    def close(self) -> None:
        self.zero()
        for t in (self.ao, self.di, *self.ci):
            t.close()


def make_motion(options: Mapping[str, Any], station: Any, shared: dict[str, Any]) -> AnalogMotion:
    return AnalogMotion(options)
