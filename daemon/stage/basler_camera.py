"""A camera driver for Basler cameras through pylon (``pip install -e ".[basler]"``: pypylon).

Options (``[camera.basler]`` in the station TOML):

    serial = ""             # the camera's serial number (GigE or USB3); "" = the first one found
    pixel_format = "Mono8"  # "Mono8", or "Mono12" / "Mono10" / "Mono16" (scaled to 8 bits unless
                            # output = "mono16"; the daemon's vision reads 8-bit frames)
    output = "mono8"        # what the stage publishes: "mono8" or "mono16" (left-aligned to 16 bits)
    exposure_us = -1.0      # ExposureTime (ExposureTimeAbs on older GigE models), µs; -1 leaves it
    gain_db = -1.0          # Gain (GainAbs), dB; -1 leaves it
    frame_rate_hz = 30.0    # AcquisitionFrameRate (…Abs); 0 = free run
    width = 0               # region of interest (0 = the sensor's full size)
    height = 0
    offset_x = 0
    offset_y = 0
    image_folder = ""       # pylon's camera emulation only (PYLON_CAMEMU=1): serve the PNGs of this
                            # folder (ImageFilename + ImageFileMode = On) instead of a test pattern
    reconnect_s = 1.0       # after the camera is lost, try to open it again this often

Timestamps: the camera's hardware timestamp of each frame (``GetTimeStamp``), moved to
CLOCK_REALTIME through a latch of the camera clock (``TimestampLatch`` on USB3,
``GevTimestampControlLatch`` on GigE) taken at start and every 10 s; a camera without a latch or
without timestamps (the emulator) is stamped with the host time at retrieval.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.schema import load_section, rule
from daemon.stage.drivers import CameraDriver, CameraFrame, CameraInfo, DriverError

_SHIFT = {"Mono8": 0, "Mono10": 2, "Mono12": 4, "Mono16": 8}  # bits above 8
RELATCH_S = 10.0


@dataclass(frozen=True)
class BaslerOptions:
    serial: str = ""
    pixel_format: str = rule("Mono8", choices=tuple(_SHIFT))
    output: str = rule("mono8", choices=("mono8", "mono16"))
    exposure_us: float = -1.0
    gain_db: float = -1.0
    frame_rate_hz: float = rule(30.0, min=0.0, max=10000.0)
    width: int = rule(0, min=0, max=65535)
    height: int = rule(0, min=0, max=65535)
    offset_x: int = rule(0, min=0, max=65535)
    offset_y: int = rule(0, min=0, max=65535)
    image_folder: str = ""
    reconnect_s: float = rule(1.0, gt=0.0, max=60.0)


def _pylon() -> Any:
    try:
        # pypylon's SWIG modules warn (DeprecationWarning) while they load; under -W error that
        # warning is raised inside their initialisation and the interpreter crashes
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            from pypylon import genicam, pylon  # noqa: F401
    except ImportError as exc:
        raise DriverError('camera.driver = "basler" needs pypylon: pip install -e ".[basler]"') from exc
    return pylon


def _set_first(cam: Any, names: tuple[str, ...], value: Any) -> str:
    """Set the first of ``names`` the camera has (SFNC names differ between models); return it."""
    from pypylon import genicam

    nodemap = cam.GetNodeMap()
    for name in names:
        try:
            node = nodemap.GetNode(name)
        except Exception:
            continue
        if node is not None and genicam.IsWritable(node):
            node.SetValue(value)
            return name
    raise DriverError(f"camera has none of {', '.join(names)} (or it is not writable)")


def _node(cam: Any, name: str) -> Any:
    from pypylon import genicam

    try:
        node = cam.GetNodeMap().GetNode(name)
    except Exception:
        return None
    return node if node is not None and genicam.IsAvailable(node) else None


class BaslerCamera(CameraDriver):
    def __init__(self, options: BaslerOptions):
        self.o = options
        self.pylon = _pylon()
        self.cam: Any = None
        self._next_try = 0.0
        self._latch: tuple[int, float, int] | None = None  # (camera ticks, ns per tick, host ns)
        self._latched_at = -1e9
        self.timestamps = "host"

    # -- opening --------------------------------------------------------------------------
    def _connect(self) -> Any:
        py, o = self.pylon, self.o
        tl = py.TlFactory.GetInstance()
        try:
            if o.serial:
                di = py.DeviceInfo()
                di.SetSerialNumber(o.serial)
                device = tl.CreateFirstDevice(di)
            else:
                device = tl.CreateFirstDevice()
        except Exception as exc:
            found = [f"{d.GetModelName()} {d.GetSerialNumber()}" for d in tl.EnumerateDevices()]
            raise DriverError(f"no Basler camera {('with serial ' + o.serial) if o.serial else 'found'}"
                              f" (found: {', '.join(found) or 'none'}): {exc}") from exc
        cam = py.InstantCamera(device)
        cam.Open()
        if o.image_folder:
            if _node(cam, "ImageFileMode") is None:
                raise DriverError("image_folder is for pylon's camera emulation only (PYLON_CAMEMU=1)")
            cam.TestImageSelector.SetValue("Off")
            cam.ImageFileMode.SetValue("On")
            cam.ImageFilename.SetValue(o.image_folder)
        cam.PixelFormat.SetValue(o.pixel_format)
        if o.width:
            cam.Width.SetValue(o.width)
        if o.height:
            cam.Height.SetValue(o.height)
        if o.offset_x:
            cam.OffsetX.SetValue(o.offset_x)
        if o.offset_y:
            cam.OffsetY.SetValue(o.offset_y)
        if o.exposure_us >= 0:
            _set_first(cam, ("ExposureTime", "ExposureTimeAbs"), float(o.exposure_us))
        if o.gain_db >= 0:
            _set_first(cam, ("Gain", "GainAbs"), float(o.gain_db))
        if o.frame_rate_hz > 0:
            _set_first(cam, ("AcquisitionFrameRateEnable",), True)
            _set_first(cam, ("AcquisitionFrameRate", "AcquisitionFrameRateAbs"), float(o.frame_rate_hz))
        return cam

    def open(self) -> CameraInfo:
        self.cam = self._connect()
        cam = self.cam
        info = cam.GetDeviceInfo()
        extra = {"serial": info.GetSerialNumber(), "device_class": info.GetDeviceClass(),
                 "sensor_pixel_format": self.o.pixel_format}
        for name in ("ExposureTime", "ExposureTimeAbs", "Gain", "GainAbs"):
            node = _node(cam, name)
            if node is not None:
                extra[name] = node.GetValue()
        self._relatch()
        extra["timestamps"] = self.timestamps
        return CameraInfo(kind="hardware", model=f"Basler {info.GetModelName()}", width=int(cam.Width.GetValue()),
                          height=int(cam.Height.GetValue()), pixel_format=self.o.output,
                          frame_rate_hz=float(self.o.frame_rate_hz or 0.0), extra=extra)

    def _relatch(self) -> None:
        """Pair the camera clock with CLOCK_REALTIME (hardware timestamps), when the camera can."""
        cam = self.cam
        self._latched_at = time.monotonic()
        for cmd, value, freq in (("TimestampLatch", "TimestampLatchValue", None),
                                 ("GevTimestampControlLatch", "GevTimestampValue", "GevTimestampTickFrequency")):
            if _node(cam, cmd) is None or _node(cam, value) is None:
                continue
            t0 = time.time_ns()
            _node(cam, cmd).Execute()
            t1 = time.time_ns()
            ticks = int(_node(cam, value).GetValue())
            ns_per_tick = 1e9 / float(_node(cam, freq).GetValue()) if freq and _node(cam, freq) else 1.0
            self._latch = (ticks, ns_per_tick, (t0 + t1) // 2)
            self.timestamps = "hardware"
            return
        self._latch = None
        self.timestamps = "host"

    def start(self) -> None:
        self.cam.StartGrabbing(self.pylon.GrabStrategy_LatestImageOnly)

    # -- frames ---------------------------------------------------------------------------
    def _lose(self) -> None:
        try:
            if self.cam is not None:
                self.cam.Close()
                self.cam.DestroyDevice()
        except Exception:
            pass
        self.cam = None
        self._next_try = time.monotonic() + self.o.reconnect_s

    def grab(self, timeout_s: float) -> CameraFrame | None:
        py = self.pylon
        if self.cam is None:
            wait = self._next_try - time.monotonic()
            if wait > 0:
                time.sleep(min(wait, timeout_s))
                return None
            try:
                self.cam = self._connect()
                self._relatch()
                self.start()
            except Exception:
                self._lose()
                return None
        try:
            if self.timestamps == "hardware" and time.monotonic() - self._latched_at > RELATCH_S:
                self._relatch()
            result = self.cam.RetrieveResult(int(timeout_s * 1000), py.TimeoutHandling_Return)
        except Exception:  # the camera was removed (GigE link down, USB unplugged)
            self._lose()
            return None
        if result is None or not result.IsValid():
            if self.cam.IsCameraDeviceRemoved():
                self._lose()
            return None
        try:
            if not result.GrabSucceeded():
                return None
            host_ns = time.time_ns()
            image = result.GetArray()
            ticks = int(result.GetTimeStamp())
        finally:
            result.Release()
        stamp_ns = host_ns
        if self._latch is not None and ticks > 0:
            t_ticks, ns_per_tick, t_host = self._latch
            stamp_ns = t_host + int((ticks - t_ticks) * ns_per_tick)
        return CameraFrame(image=self._convert(image), stamp_ns=stamp_ns)

    def _convert(self, image: np.ndarray) -> np.ndarray:
        shift = _SHIFT[self.o.pixel_format]
        if self.o.output == "mono8":
            return image if shift == 0 else (image >> shift).astype(np.uint8)
        return (image.astype(np.uint16) << (8 - shift)) if shift < 8 else image.astype(np.uint16)

    def stop(self) -> None:
        if self.cam is not None and self.cam.IsGrabbing():
            self.cam.StopGrabbing()

    def close(self) -> None:
        if self.cam is not None:
            self.stop()
            self.cam.Close()
            self.cam = None


def make_camera(options: Mapping[str, Any], station: Any, shared: dict[str, Any]) -> BaslerCamera:
    return BaslerCamera(load_section(BaslerOptions, options, "camera.basler"))
