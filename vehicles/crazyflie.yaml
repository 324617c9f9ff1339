# Bitcraze Crazyflie 2.x indoors (the paper's experiments): velocity world setpoints through the
# commander, conservative indoor limits.
name: crazyflie
autopilot: crazyflie
description: Crazyflie 2.x, indoor limits, velocity setpoints.
max_speed: 1.0                # m/s: indoor flight in a motion-capture arena
max_accel: 2.0                # m/s^2
velocity_time_constant: 0.1   # s: the on-board velocity PID settles within a few 100 Hz cycles
setpoint: velocity
altitude: 1.0                 # m
