"""Pure control: step models, rule tables, controllers, Kalman smoothing, positioning.

Arrays and frozen dataclasses in, results out; no sockets, clocks, threads or globals.
"""

from daemon.control.steps import OnlineGainEstimator, StepModel
from daemon.control.rules import Compensator, RuleTable
from daemon.control.policy import (
    CONTROLLERS,
    AxisController,
    BeliefController,
    BeliefPolicy,
    DPController,
    DPPolicy,
    GreedyController,
    PaperController,
    StopRule,
    candidate_voltages,
    deadline_probability,
    make_controller,
)
from daemon.control.kalman import AxisKalman, StageKalman, quantisation_variance_um2
from daemon.control.positioning import (
    PositioningResult,
    Positioner,
    PulseCommand,
    VisionMeasurement,
    run_positioning,
)
from daemon.control.characteristic import (
    CharacteristicMatrix,
    IdentificationLimits,
    check_characteristic_matrix,
    default_move_pattern,
    identify_characteristic_matrix,
)
from daemon.control.characterize import (
    CharacterizationPlan,
    CharacterizationPlanner,
    CharacterizationResult,
    VoltageStats,
    estimate_voltage_stats,
)
from daemon.control.alignment import (
    AlignmentConfig,
    AlignmentIteration,
    AlignmentResult,
    AlignmentStepper,
    AwaitFrame,
    IdentificationResult,
    IdentificationStepper,
    MarkMeasurement,
    paper_positioner_factory,
)
