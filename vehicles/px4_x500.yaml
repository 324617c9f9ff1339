# Holybro X500 on PX4: limits from PX4's multicopter defaults (MPC_XY_VEL_MAX, MPC_ACC_HOR_MAX).
name: px4_x500
autopilot: px4
description: Holybro X500 v2 on PX4, offboard velocity setpoints.
max_speed: 12.0               # m/s (MPC_XY_VEL_MAX)
max_accel: 5.0                # m/s^2 (MPC_ACC_HOR_MAX)
velocity_time_constant: 0.3   # s
setpoint: velocity
altitude: 15.0                # m
span: 0.75                    # m tip to tip: 0.5 m motor to motor plus 10-inch propellers (safety.min_separation: twice it)
