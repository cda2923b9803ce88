"""mecanum-jax: the non-holonomic four-wheel mecanum vehicle of Becker et al. (2014) in JAX.

Importing this package changes no JAX setting.  The model and the integrator work in float32
and float64 alike (the dtype follows the inputs); the identification needs float64: call
:func:`enable_x64` at the start of a script (the command line does it itself).
"""

from .precision import PrecisionError, enable_x64, require_x64, x64_enabled
from .batch import Progress, ProgressReporter, batch_size, map_batched  # noqa: E402
from .dynamics import (  # noqa: E402
    MODELS,
    accelerations,
    accelerations_body,
    accelerations_holonomized,
    accelerations_inertial,
    body_frame_acceleration,
    body_mass_matrix,
    effective_torques,
    friction_torques,
    generalized_forces,
    kinetic_energy,
)
from .integrate import FORMS, State, Trajectory, final_state, rest_state, rk4_step, simulate  # noqa: E402
from .kinematics import (  # noqa: E402
    WHEEL_NAMES,
    LockedAxleMotion,
    body_to_world,
    body_velocity_from_wheel_rates,
    constraint_matrix,
    locked_axle_motion,
    wheel_matrix,
    wheel_rates_from_body,
    wheel_rates_from_world,
    world_to_body,
)
from .params import (  # noqa: E402
    PARAM_NAMES,
    PARAM_UNITS,
    ParameterError,
    Params,
    inertia_about_C,
    nexus_params,
    total_mass,
    wheel_inertia_ratio,
    yaw_inertia,
)
from .logs import (  # noqa: E402
    DEFAULT_TOPICS,
    JOINT_VELOCITY_UNITS,
    ROLE_TYPES,
    SPEC_VEHICLE_KEYS,
    BadDataError,
    DamagedLogError,
    LogError,
    LogSpec,
    LogWarning,
    MissingTopicsError,
    NotMcapError,
    RunLog,
    SpecError,
    Stream,
    WheelNameError,
    WrongTypeError,
    describe_log,
    load_run,
    save_run,
    spec_from_toml,
    zoh_resample,
)
from .mounting import (  # noqa: E402
    MOUNT_NAMES, Mounting, lever_arm, point_acceleration, point_pose, point_velocity, split_vehicle,
)
from .sensors import REALISTIC, SensorModel, record, run_from_trajectory  # noqa: E402
from .scenarios import MOTIONS, SCENARIOS, Scenario, paper_scenario, ramp_torques, recorded_scenario  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "PrecisionError", "enable_x64", "require_x64", "x64_enabled",
    "MOUNT_NAMES", "Mounting", "lever_arm", "point_acceleration", "point_pose", "point_velocity", "split_vehicle",
    "DEFAULT_TOPICS", "BadDataError", "DamagedLogError", "LogError", "LogWarning",
    "MissingTopicsError", "NotMcapError", "REALISTIC", "RunLog", "SensorModel", "Stream",
    "WheelNameError", "WrongTypeError", "describe_log", "load_run", "record", "run_from_trajectory",
    "save_run", "zoh_resample",
    "JOINT_VELOCITY_UNITS", "LogSpec", "ROLE_TYPES", "SPEC_VEHICLE_KEYS", "SpecError", "spec_from_toml",
    "FORMS", "LockedAxleMotion", "MODELS", "MOTIONS", "PARAM_NAMES", "PARAM_UNITS", "ParameterError",
    "Params", "Progress", "ProgressReporter", "SCENARIOS", "Scenario", "State", "Trajectory", "WHEEL_NAMES",
    "accelerations", "accelerations_body", "accelerations_holonomized",
    "accelerations_inertial", "batch_size", "body_frame_acceleration", "body_mass_matrix", "body_to_world",
    "body_velocity_from_wheel_rates", "constraint_matrix", "effective_torques",
    "friction_torques", "generalized_forces", "inertia_about_C", "kinetic_energy",
    "locked_axle_motion", "map_batched", "nexus_params", "paper_scenario", "ramp_torques", "recorded_scenario",
    "final_state", "rest_state", "rk4_step", "simulate", "total_mass", "wheel_inertia_ratio",
    "wheel_matrix", "wheel_rates_from_body", "wheel_rates_from_world", "world_to_body",
    "yaw_inertia",
]
