# The quadrotor of the paper's AirSim simulations: a generic multicopter flown with acceleration setpoints.
name: generic_quad
autopilot: px4
description: Generic quadrotor of the paper's simulations (AirSim); acceleration setpoints.
max_speed: 10.0               # m/s, horizontal
max_accel: 5.0                # m/s^2, horizontal (PX4 MPC_ACC_HOR_MAX default)
velocity_time_constant: 0.2   # s, first-order velocity loop (used with velocity setpoints)
setpoint: acceleration
altitude: 15.0                # m
span: 0.5                     # m tip to tip (safety.min_separation defaults to twice it)
