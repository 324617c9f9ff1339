# The paper's lab set-up, short, for Crazyflies through cflib: four Crazyflies enclose a ground robot
# moving at a constant 0.1 m/s (experiment 1, missions/lab_constant.yaml, 20 s instead of 120 s).
#
#   swarmctl fly missions/lab_crazyflie.yaml --realtime     # real cflib against the Crazyflie personality
#
# In real time a crazyflie-profile mission flies through cflib (swarmctl.link.crazyflie) against the
# emulator's Crazyflie personality (python -m sitl.crazyflie, started as a child); in lockstep it flies
# the MAVLink emulator's PX4 stand-in with the Crazyflie's limits. docs/hardware.md has the lab set-up
# with real Crazyflies (vehicles.fleet URLs) and what was exercised without hardware.
# 20 s is short of convergence (the formation settles in 35-90 s with the paper's gains): the CI test
# (tests/runtime/test_fly_crazyflie.py) asserts the bounds measured on this flight, not the paper's.
name: lab-crazyflie
seed: 1
duration: 20                    # s of formation (takeoff to touchdown about 27 s, connect to disarm 29 s)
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
  odometry_noise: 0.001         # motion-capture derived (the lab's OptiTrack)
  range_noise: 0.001
  target_noise: 0.001
  camera_fov_deg: 140
world:
  process_noise: 0.0001
metrics: {tail_fraction: 0.25}
safety:
  hard_separation: 0.08          # m: Crazyflies this close touch (92 mm across): all hold, then land
