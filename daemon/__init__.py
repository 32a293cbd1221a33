"""nanoalign: nanometre alignment of a fiducial mark with machine vision and piezo motors.

Subpackages:
- ``daemon.vision``  — pure machine vision: frames in, mark centre (+ covariance) out.
- ``daemon.control`` — pure control: rule tables, characterisation, characteristic matrix,
  Kalman smoothing, pulse selection.
- ``daemon.sim``     — the simulated stage and camera (in-process and as a Zenoh process).
- ``daemon.io``      — every edge: config files, Zenoh keys and messages, Rerun, persistence.
- ``daemon.paper``   — the figures of Kuo et al. (Mechatronics 2008) in one place.
"""

__version__ = "0.1.0"
