"""Pure-function error-state filter fusing IMU and radar ego-velocity (docs/design.md).

    from egovel_jax import ekf
    inputs = ekf.make_filter_inputs(t_imu, gyro, accel, t_radar, v_radar, cov_radar)
    params = ekf.make_params(R_imu_radar=R_IR, p_imu_radar=p_IR)
    init = ekf.init_from_data(params, inputs)
    out = ekf.jit_filter()(params, inputs, init)  # the paper's EKF update
    out = ekf.jit_filter()(params, inputs, init, update="ukf")  # or "iekf", docs/filter_updates.md

`reference.run_filter_reference` is the same filter as a plain NumPy loop.
"""

from egovel_jax.ekf.filter import (
    CPU_COMPILER_OPTIONS,
    DEFAULT_GATE,
    ERROR_STATE_DIM,
    ROBUST_DEFAULTS,
    UPDATE_OPTIONS,
    UPDATES,
    FilterInit,
    FilterOutputs,
    FilterParams,
    NavState,
    SourceState,
    initial_source_state,
    inject_error,
    jit_filter,
    make_params,
    measurement_covariance,
    measurement_jacobian,
    measurement_model,
    run_filter,
)
from egovel_jax.ekf.init import (
    init_from_data,
    init_from_groundtruth,
    initial_covariance,
    source_from_data,
)
from egovel_jax.ekf.inputs import (
    FilterInputs,
    StepSchedule,
    make_filter_inputs,
    stack_filter_inputs,
)

__all__ = [
    "CPU_COMPILER_OPTIONS",
    "DEFAULT_GATE",
    "ERROR_STATE_DIM",
    "FilterInit",
    "FilterInputs",
    "FilterOutputs",
    "FilterParams",
    "NavState",
    "ROBUST_DEFAULTS",
    "SourceState",
    "StepSchedule",
    "UPDATES",
    "UPDATE_OPTIONS",
    "init_from_data",
    "init_from_groundtruth",
    "initial_covariance",
    "initial_source_state",
    "inject_error",
    "jit_filter",
    "make_filter_inputs",
    "make_params",
    "measurement_covariance",
    "measurement_jacobian",
    "measurement_model",
    "run_filter",
    "source_from_data",
    "stack_filter_inputs",
]
