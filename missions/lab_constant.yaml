# Paper, experiment 1: four Crazyflies enclose a DJI RoboMaster moving at a constant 0.1 m/s.
# In the lab every measurement was derived from OptiTrack motion capture, so the sensor noise here is
# about 1 mm, and the "camera" footprint is wide (140 deg at 1 m: 2.7 m) because visibility there was
# limited only by the cylinder's line-of-sight test, not by a real lens.
name: lab-constant
seed: 1
duration: 120                   # s
period: 0.1
vehicles:
  profile: crazyflie
  count: 4
  initial_positions: [[-0.7, 0.5], [-1.7, 1.0], [-2.3, 0.3], [-1.0, -1.0]]
  altitude: 1.0
topology: {kind: ring, weight: 0.3333, target_weight: 0.3333}
target:
  initial_position: [-1.5, 0]
  motion: {kind: constant_velocity, velocity: [0.1, 0]}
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
