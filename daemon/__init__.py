"""nanoalign: nanometre alignment of a fiducial mark with machine vision and piezo motors.

Subpackages:
- ``daemon.vision``  — pure machine vision: frames in, mark centre (+ covariance) out.
- ``daemon.control`` — pure control: rule tables, characterisation, characteristic matrix,
  Kalman smoothing, pulse selection.
- ``daemon.sim``     — the simulated stage and camera (in-process and as a Zenoh process).
- ``daemon.io``      — every edge: config files, Zenoh keys and messages, Rerun, persistence.
- ``daemon.paper``   — the figures of Kuo et al. (Mechatronics 2008) in one place.
- ``daemon.Station`` — the Python client of a running daemon (``daemon.client``).
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    # ``from daemon import Station``: the client is imported on first use (it needs Zenoh)
    if name == "Station":
        from daemon.client import Station

        return Station
    raise AttributeError(f"module 'daemon' has no attribute {name!r}")
