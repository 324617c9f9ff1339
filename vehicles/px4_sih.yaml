# PX4's SIH quadrotor (airframe 10040, sihsim_quadx): the simulator-in-hardware model that PX4 SITL flies without
# Gazebo. A 1 kg quad with strong linear drag (SIH_KDV 1 N per m/s), PX4's multicopter defaults for the limits.
name: px4_sih
autopilot: px4
description: PX4 SIH quadrotor (airframe 10040), offboard velocity targets with an acceleration feed-forward.
max_speed: 12.0               # m/s (MPC_XY_VEL_MAX)
max_accel: 5.0                # m/s^2 (MPC_ACC_HOR_MAX)
velocity_time_constant: 0.55  # s: 1 / MPC_XY_VEL_P_ACC (1.8), with velocity setpoints
setpoint: acceleration
px4_acceleration: velocity_target  # integrated velocity targets with a feed-forward (swarmctl.link.autopilot.Px4)
altitude: 15.0                # m
span: 0.5                     # m tip to tip: SIH's default quadrotor, 450-class (safety.min_separation defaults to twice it)
accel_lag: 0.2                # s: its tilt realises an acceleration this late (0.35 s tracked worse)
linear_drag: 1.0              # 1/s: SIH_KDV / SIH_MASS
