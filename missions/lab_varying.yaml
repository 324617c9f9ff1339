# Paper, experiment 2: the RoboMaster drives a circle of radius 1 m at 0.1 m/s from [-1, 0].
# In the lab every measurement was derived from OptiTrack motion capture, so the sensor noise here is
# about 1 mm, and the "camera" footprint is wide (140 deg at 1 m: 2.7 m) because visibility there was
# limited only by the cylinder's line-of-sight test, not by a real lens.
name: lab-varying
seed: 1
duration: 120                   # s
period: 0.1
vehicles:
  profile: crazyflie
  count: 4
  initial_positions: [[-1.5, 1.0], [-1.0, -1.0], [-2.0, 0.3], [-0.5, 0.5]]
  altitude: 1.0
topology: {kind: ring, weight: 0.3333, target_weight: 0.3333}
target:
  initial_position: [-1, 0]
  motion: {kind: circle, center: [0, 0], radius: 1.0, speed: 0.1}
formation:
  radius: 0.4
  phase_step: 0.05
controller:
  kp: 0.9
  kv: 0.5
  u_max: 0.7
  setpoint: velocity
  collision: {k1: 30, k2: 5, d_safe: 0.55, u_max: 0.5}
sensors:
  odometry_noise: 0.001         # motion-capture derived
  range_noise: 0.001
  target_noise: 0.001
  camera_fov_deg: 140
world:
  process_noise: 0.0001
metrics: {tail_fraction: 0.25}
safety:
  hard_separation: 0.08          # m: Crazyflies this close touch (92 mm across): all hold, then land. Closest: 0.33 m headless, 0.11 m over MAVLink
