# A 3DR-class quadrotor (Iris/Solo size) on ArduCopter 4.x, flown in GUIDED. The limits are ArduCopter's
# defaults for the parameters that bound GUIDED velocity and acceleration targets.
name: ardupilot_copter
autopilot: ardupilot
description: 3DR-class quad on ArduCopter, GUIDED velocity or acceleration targets, ArduCopter's default limits.
max_speed: 5.0                # m/s: WPNAV_SPEED 500 cm/s, the default of older ArduCopter releases (recent ones
                              # raise it to 1000 cm/s; LOIT_SPEED is 1250 cm/s): kept at 5 m/s for a 3DR-class frame
max_accel: 2.5                # m/s^2: WPNAV_ACCEL 250 cm/s/s
velocity_time_constant: 0.33  # s: the lag of GUIDED targets in SITL (1 m/s^2 for 3 s gave 2.6-2.7 m/s)
setpoint: velocity            # 3527 (velocity) in GUIDED; missions may ask for acceleration (3135, integrated)
altitude: 15.0                # m above home (NAV_TAKEOFF param 7 is relative; climb at WPNAV_SPEED_UP 250 cm/s)
span: 0.5                     # m tip to tip: a 450-class quad (safety.min_separation defaults to twice it)
failsafe:                     # set by swarmctl fly before arming, as ArduCopter parameters (docs/flying.md):
  offboard_loss_timeout: 1.0  # s: GUID_TIMEOUT (ArduCopter's default 3 s); then the vehicle stops and holds
  offboard_loss_action: hold  # the only action ArduCopter's guided timeout has (it stays in GUIDED)
  link_loss_timeout: 5        # s: FS_GCS_TIMEOUT (default 5 s), watching MAV_GCS_SYSID = 245 (swarmctl)
  link_loss_action: land      # FS_GCS_ENABLE 5 (Land)
  low_battery_action: land    # BATT_FS_CRT_ACT 1 (Land)
  geofence_action: hold       # FENCE_ACTION 4 (Brake or Land); FENCE_ENABLE and the fence stay the operator's
