"""A camera driver on OpenCV: a V4L2/UVC device, a GStreamer pipeline, a video file or an image folder.

Options (``[camera.opencv]`` in the station TOML):

    source = "0"            # a device index ("0" = /dev/video0), a device path, a GStreamer
                            # pipeline ending in "appsink", a video file, or a folder of images
    backend = "auto"        # "auto", "v4l2", "gstreamer" or "ffmpeg" (cv2.CAP_* of the capture)
    width = 0               # ask a device for this capture size (0: its default)
    height = 0
    frame_rate_hz = 0.0     # files and folders are paced at this rate (0: the file's own, else 30);
                            # a device is asked for it (0: its default)
    loop = true             # files and folders start again at their end (false: frames stop there)
    pixel_format = "mono8"  # "mono8", or "mono16" to keep 16-bit sources (folders of 16-bit PNG/TIFF)
    exposure = -1.0         # CAP_PROP_EXPOSURE in the device's own units (-1: leave it)
    gain = -1.0             # CAP_PROP_GAIN (-1: leave it)
    reconnect_s = 1.0       # after a lost device or file, try to open it again this often

Frames are converted to mono (BGR -> grey); 16-bit sources are scaled to 8 bits unless
``pixel_format = "mono16"``. The timestamp is the capture time: V4L2's buffer timestamp when
OpenCV reports one (CAP_PROP_POS_MSEC on CLOCK_MONOTONIC, moved to CLOCK_REALTIME), else the
moment the frame was read. A lost source (unplugged camera, file gone) makes ``grab`` return
None — the stage says "no camera frame", the daemon faults "camera frames lost" — and the driver
re-opens it every ``reconnect_s``; frames then come back by themselves.

This file is also the worked example of docs/drivers.md.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from daemon.io.clock import Deadlines
from daemon.schema import load_section, rule
from daemon.stage.drivers import CameraDriver, CameraFrame, CameraInfo, DriverError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".pgm", ".bmp", ".jpg", ".jpeg")
_BACKENDS = {"auto": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2, "gstreamer": cv2.CAP_GSTREAMER, "ffmpeg": cv2.CAP_FFMPEG}


@dataclass(frozen=True)
class OpenCVOptions:
    source: str = "0"
    backend: str = rule("auto", choices=tuple(_BACKENDS))
    width: int = rule(0, min=0, max=16384)
    height: int = rule(0, min=0, max=16384)
    frame_rate_hz: float = rule(0.0, min=0.0, max=1000.0)
    loop: bool = True
    pixel_format: str = rule("mono8", choices=("mono8", "mono16"))
    exposure: float = -1.0
    gain: float = -1.0
    reconnect_s: float = rule(1.0, gt=0.0, max=60.0)


def to_mono(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """(h, w) uint8 (or uint16 for ``mono16``) from a grey, BGR or BGRA image of 8 or 16 bits."""
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = image[:, :, 0] if image.shape[2] == 1 else cv2.cvtColor(image, code)
    if image.dtype == np.uint16:
        return image if pixel_format == "mono16" else (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise DriverError(f"frame of dtype {image.dtype}: expected 8 or 16 bits")
    return image.astype(np.uint16) << 8 if pixel_format == "mono16" else image


class _Folder:
    """A folder of images, read in name order, like a capture."""

    def __init__(self, path: Path):
        self.path = path
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if path.is_dir() else []
        self.i = 0

    def isOpened(self) -> bool:  # noqa: N802 (cv2.VideoCapture's names)
        return bool(self.files)

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.i >= len(self.files):
            return False, None
        img = cv2.imread(str(self.files[self.i]), cv2.IMREAD_UNCHANGED)
        self.i += 1
        return img is not None, img

    def rewind(self) -> None:
        self.i = 0

    def get(self, prop: int) -> float:
        return 0.0

    def release(self) -> None:
        pass


class OpenCVCamera(CameraDriver):
    def __init__(self, options: OpenCVOptions):
        self.o = options
        self._cap: Any = None
        self._kind = self._classify(options.source)
        self._timer: Deadlines | None = None
        self._next_try = 0.0
        self._shape: tuple[int, int] | None = None
        self._first: np.ndarray | None = None

    @staticmethod
    def _classify(source: str) -> str:
        if source.isdigit() or source.startswith("/dev/video"):
            return "device"
        if "appsink" in source or "!" in source:
            return "gstreamer"
        return "folder" if Path(source).is_dir() else "file"

    # -- opening --------------------------------------------------------------------------
    def _open(self) -> Any:
        o, kind = self.o, self._kind
        if kind == "folder" or (kind == "file" and Path(o.source).is_dir()):
            return _Folder(Path(o.source))
        if kind == "gstreamer" and "GStreamer:                   NO" in cv2.getBuildInformation():
            raise DriverError("this OpenCV has no GStreamer support (opencv-python-headless is built without it): "
                              "install an OpenCV built with GStreamer, or use a device index or a file")
        if kind == "file" and not Path(o.source).exists():
            return None
        backend = _BACKENDS["gstreamer"] if kind == "gstreamer" else _BACKENDS[o.backend]
        src: Any = int(o.source) if o.source.isdigit() else o.source
        cap = cv2.VideoCapture(src, backend)
        if not cap.isOpened():
            cap.release()
            return None
        if kind == "device":
            for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, o.width), (cv2.CAP_PROP_FRAME_HEIGHT, o.height),
                                (cv2.CAP_PROP_FPS, o.frame_rate_hz)):
                if value > 0:
                    cap.set(prop, value)
            if o.exposure >= 0:
                cap.set(cv2.CAP_PROP_EXPOSURE, o.exposure)
            if o.gain >= 0:
                cap.set(cv2.CAP_PROP_GAIN, o.gain)
        return cap

    def open(self) -> CameraInfo:
        self._cap = self._open()
        if self._cap is None or not self._cap.isOpened():
            raise DriverError(f"camera source {self.o.source!r} ({self._kind}) cannot be opened")
        ok, img = self._cap.read()
        if not ok or img is None:
            raise DriverError(f"camera source {self.o.source!r} ({self._kind}) gives no frame")
        self._first = to_mono(img, self.o.pixel_format)
        self._shape = self._first.shape
        rate = self.o.frame_rate_hz or (self._cap.get(cv2.CAP_PROP_FPS) if self._kind != "folder" else 0.0) or 30.0
        self.rate_hz = float(rate)
        if self._kind in ("file", "folder"):
            self._timer = Deadlines(1.0 / self.rate_hz)  # a file is read as fast as asked: pace it
        h, w = self._shape
        return CameraInfo(kind="hardware", model=f"OpenCV {cv2.__version__} {self._kind}", width=w, height=h,
                          pixel_format=self.o.pixel_format, frame_rate_hz=self.rate_hz,
                          extra={"source": self.o.source, "source_kind": self._kind})

    # -- frames ---------------------------------------------------------------------------
    def _lose(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None
        self._next_try = time.monotonic() + self.o.reconnect_s

    def _stamp_ns(self, cap: Any) -> int:
        now_ns = time.time_ns()
        if self._kind == "device":
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)  # V4L2: the buffer's CLOCK_MONOTONIC time
            age_s = time.monotonic() - ms * 1e-3
            if ms > 0 and 0.0 <= age_s < 1.0:
                return now_ns - int(age_s * 1e9)
        return now_ns

    def grab(self, timeout_s: float) -> CameraFrame | None:
        if self._cap is None:
            wait = self._next_try - time.monotonic()
            if wait > 0:
                time.sleep(min(wait, timeout_s))
                return None
            self._cap = self._open()
            if self._cap is None or not self._cap.isOpened():
                self._lose()
                return None
            if self._timer is not None:
                self._timer.start()
        if self._timer is not None:
            self._timer.wait()
        if self._first is not None:  # the frame open() read to learn the size
            img, self._first = self._first, None
            return CameraFrame(image=img, stamp_ns=time.time_ns())
        ok, img = self._cap.read()
        if (not ok or img is None) and self._kind in ("file", "folder"):
            if not self.o.loop:
                return None  # the end of a dry run: frames stop
            self._rewind()
            ok, img = self._cap.read() if self._cap is not None else (False, None)
        if not ok or img is None:
            self._lose()
            return None
        return CameraFrame(image=to_mono(img, self.o.pixel_format), stamp_ns=self._stamp_ns(self._cap))

    def _rewind(self) -> None:
        if isinstance(self._cap, _Folder):
            self._cap = self._open()  # list the folder again: it may have changed (or gone)
            if not self._cap.isOpened():
                self._lose()
        else:
            self._cap.release()
            self._cap = self._open()
            if self._cap is None:
                self._lose()

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def make_camera(options: Mapping[str, Any], station: Any, shared: dict[str, Any]) -> OpenCVCamera:
    return OpenCVCamera(load_section(OpenCVOptions, options, "camera.opencv"))
