"""The exception hierarchy of nanoalign, documented in one place.

NanoalignError                  base of everything raised on purpose
├── ConfigError                 a config value is missing, of the wrong type or out of range;
│                               the message names the key, the value and what was expected
├── ProtocolError               a message on the wire cannot be decoded or is not valid
│                               (wrong version, missing field, NaN, out of range)
├── CalibrationError            a calibration or characterisation file is corrupt, or an
│                               identification result is refused (ill-conditioned, mirrored, ...)
├── FitError                    a geometric fit is ill-posed (fewer than 3 points, collinear)
├── StageError                  the stage refused or failed a command (limit, not homed, gone)
└── RequestRefused              the daemon refused an operator request; ``reply`` is its JSON
                                error reply (``{"ok": false, "error": ...}``)

"No fiducial found" is *not* an exception: vision returns a result with ``found=False`` and a
reason. I/O failures surface once in the loop, which puts the stage in a safe state (0 V).
"""


class NanoalignError(Exception):
    """Base class of every error nanoalign raises on purpose."""


class ConfigError(NanoalignError, ValueError):
    """A configuration value is missing, malformed or out of range."""


class ProtocolError(NanoalignError, ValueError):
    """A message on the wire is malformed or invalid."""


class CalibrationError(NanoalignError, ValueError):
    """A calibration/characterisation result or file cannot be trusted."""


class FitError(NanoalignError, ValueError):
    """A geometric fit is ill-posed."""


class StageError(NanoalignError, RuntimeError):
    """The stage refused or failed a command."""


class RequestRefused(NanoalignError):
    """The daemon refused an operator request (its error reply is ``reply``)."""

    def __init__(self, message: str, reply: dict | None = None):
        super().__init__(message)
        self.reply = reply if reply is not None else {"ok": False, "error": message}
