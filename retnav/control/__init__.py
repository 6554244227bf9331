"""Trajectory generation and control: DDP, the navigation problem, MPC and baselines.

Pure numerics (numpy/scipy); knows nothing of the simulator. See docs/control.md.
"""

from retnav.control.baselines import (
    CONTROLLER_KINDS,
    NoChanceMPC,
    OpenSkyConfig,
    OpenSkyController,
    make_controller,
)
from retnav.control.constraints import (
    ChanceConstraintLike,
    EllipsoidLevelConstraint,
    rcm_error_mm,
)
from retnav.control.costs import CostWeights
from retnav.control.ddp import (
    DDPOptions,
    DDPResult,
    DDPSolver,
    Evaluation,
    LinearQuadraticProblem,
    LQModel,
    shift_controls,
)
from retnav.control.mpc import MPCCommand, MPCConfig, MPCController, zero_velocity_command
from retnav.control.problem import (
    SLACK_COLUMNS,
    NavigationConfig,
    NavigationProblem,
    NavTrajectory,
    project_control,
)

__all__ = [
    "CONTROLLER_KINDS",
    "ChanceConstraintLike",
    "CostWeights",
    "DDPOptions",
    "DDPResult",
    "DDPSolver",
    "EllipsoidLevelConstraint",
    "Evaluation",
    "LQModel",
    "LinearQuadraticProblem",
    "make_controller",
    "MPCCommand",
    "MPCConfig",
    "MPCController",
    "NavTrajectory",
    "NavigationConfig",
    "NavigationProblem",
    "NoChanceMPC",
    "OpenSkyConfig",
    "OpenSkyController",
    "SLACK_COLUMNS",
    "project_control",
    "rcm_error_mm",
    "shift_controls",
    "zero_velocity_command",
]
