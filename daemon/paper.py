"""Figures of Kuo et al., "Precision nano-alignment system using machine vision with motion
controlled by piezoelectric motor", Mechatronics 18 (2008) 21-34, in one place.

Signs restored from the table arithmetic (see the project's spec). Units: drive voltage in the
paper's +-1.0 V units, displacement in micrometres per 30 ms driving time (10 ms on, 20 ms off).
Nothing here is used as a hidden constant: the simulated stage and the controllers take these
as *defaults* that configuration can replace.
"""

from __future__ import annotations

from types import MappingProxyType

#: Table 1 — displacement per pulse (µm), per axis: voltage -> (mean, SD).
TABLE1: MappingProxyType = MappingProxyType(
    {
        "x": MappingProxyType(
            {
                -1.0: (-1.424, 0.38),
                -0.7: (-0.208, 0.094),
                -0.4: (-0.157, 0.05),
                -0.3: (-0.055, 0.025),
                0.3: (0.041, 0.02),
                0.4: (0.134, 0.051),
                0.7: (0.249, 0.09),
                1.0: (1.212, 0.48),
            }
        ),
        "y": MappingProxyType(
            {
                -1.0: (-1.4, 0.48),
                -0.8: (-0.226, 0.105),
                -0.5: (-0.13, 0.062),
                -0.35: (-0.055, 0.022),
                0.35: (0.042, 0.016),
                0.5: (0.113, 0.045),
                0.8: (0.473, 0.125),
                1.0: (1.567, 0.419),
            }
        ),
    }
)

#: Table 2 — rule-based controller, per axis: thresholds P1..P8 (µm) and voltages V1..V8.
#: Rules: E < P1 -> -1.0 V; Pi <= E < Pi+1 -> Vi (i = 1..7); E >= P8 -> +1.0 V.
TABLE2_THRESHOLDS_UM: MappingProxyType = MappingProxyType(
    {
        "x": (-0.68, -0.31, -0.11, -0.02, 0.02, 0.08, 0.28, 0.64),
        "y": (-0.75, -0.34, -0.09, -0.02, 0.02, 0.08, 0.26, 0.76),
    }
)
TABLE2_VOLTAGES: MappingProxyType = MappingProxyType(
    {
        "x": (-0.7, -0.4, -0.3, 0.0, 0.3, 0.4, 0.7, 1.0),
        "y": (-0.8, -0.5, -0.35, 0.0, 0.35, 0.5, 0.8, 1.0),
    }
)
#: The voltage below P1 (and the paper's maximum).
TABLE2_BELOW_P1_V = -1.0
TABLE2_ABOVE_P8_V = 1.0

#: Table 4 — identified characteristic matrices A (image px per µm of stage motion), A·Z = B.
TABLE4_CASE_I = ((3.50084, 0.00076), (0.10049, 3.60154))
TABLE4_CASE_II = ((3.50077, 0.00034), (0.10008, 3.40009))

#: Table 5 — worked cases: start offsets and final errors (µm), (x, y).
TABLE5 = MappingProxyType(
    {
        "Case I": {"start_um": (0.200, 0.211), "final_um": (0.008, 0.004)},
        "Case II": {"start_um": (0.305, 0.202), "final_um": (0.006, 0.004)},
    }
)

#: Driving time of one pulse (s) and its on-time (s), Section 3.1.
PULSE_PERIOD_S = 0.030
PULSE_ON_S = 0.010

#: Linear scale resolution (µm per count).
ENCODER_UM_PER_COUNT = 0.020

#: Travel (µm): X table 150 mm, Y table 100 mm.
TRAVEL_UM = MappingProxyType({"x": 150_000.0, "y": 100_000.0})

#: Camera: Sony XC-ST50, 768 x 494 effective pixels, 8 bit.
CAMERA_WIDTH_PX = 768
CAMERA_HEIGHT_PX = 494

#: Fiducial hole diameter (µm).
MARK_DIAMETER_UM = 30.0

#: Alignment tolerance (µm) the paper reports.
TOLERANCE_UM = 0.020
