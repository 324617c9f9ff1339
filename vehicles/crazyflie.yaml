# Bitcraze Crazyflie 2.x indoors (the paper's experiments): velocity world setpoints through the
# commander, conservative indoor limits. The firmware's PID position controller caps the velocity at
# 1 m/s per axis (posCtlPid xyVelMax) and the tilt at 20 deg (9.81 tan 20 = 3.6 m/s^2 at most); its
# velocity PID asks 25 deg of tilt per m/s of error, about 4.3 m/s^2 per m/s, a first-order loop of
# 0.23 s before the attitude loop's own lag.
name: crazyflie
autopilot: crazyflie
description: Crazyflie 2.x, indoor limits, velocity setpoints.
max_speed: 1.0                # m/s: the firmware's xyVelMax, and plenty in a motion-capture arena
max_accel: 2.0                # m/s^2: below the 20 deg tilt limit's 3.6, for a margin indoors
velocity_time_constant: 0.25  # s: the velocity PID (0.23 s) plus the attitude loop
setpoint: velocity
altitude: 1.0                 # m
span: 0.092                   # m: 92 mm motor to motor (safety.min_separation defaults to twice it)
