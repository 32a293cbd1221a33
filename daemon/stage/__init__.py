"""The stage side of nanoalign: the protocol server, the driver interfaces, drivers, conformance.

- ``daemon.stage.rules``       every rule of docs/protocol.md, pure (no sockets, threads, clocks)
- ``daemon.stage.server``      ``StageServer``: the rules on Zenoh, over one motion and one camera driver
- ``daemon.stage.drivers``     the two interfaces a driver implements, and the registry by name
- ``daemon.stage.config``      a station's TOML: which drivers, server settings, Zenoh
- ``daemon.stage.opencv_camera``, ``daemon.stage.basler_camera``   camera drivers
- ``daemon.stage.analog_motion``   a documented skeleton for a real controller (refuses to start)
- ``daemon.stage.conformance`` ``nanoalign conformance``: every rule checked against a running stage
See docs/drivers.md.
"""
