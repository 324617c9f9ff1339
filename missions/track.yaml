# Paper, simulation 1: four UAVs enclose and track a target moving at a constant velocity.
name: track-constant
seed: 1
duration: 150                   # s
period: 0.1                     # T, s
vehicles:
  profile: generic_quad
  count: 4
  initial_positions: [[1, -3], [-3, 1], [-1, 2], [-2, -1]]   # m, world frame (simulation only)
  altitude: 15                  # m
topology:
  kind: ring
  weight: 0.3333                # a_ij
  target_weight: 0.3333         # a_i0
target:
  initial_position: [0, 0]
  motion: {kind: constant_velocity, velocity: [1, 0]}
formation:
  radius: 4                     # rho, m
  phase_step: 0.05              # delta theta, rad per step
estimator:
  rlse: {forgetting: 0.9, gamma0: 1.0}
  dkf: {consensus_gain: 0.1, p0: 1.0, target_process_noise: 0.04, vehicle_process_noise: 0.001}
controller:
  kp: 0.9
  # The paper's k_v is 0.5. With the collision term on, a start that the term pushes apart can leave the
  # saturated k_v = 0.5 loop in a large circling oscillation (seed 19: formation tail 4.8 m); k_v = 1.0,
  # well inside Theorem 2's interval, damps it, and its tails are lower on every seed (docs/safety.md).
  kv: 1.0
  # U_trac: the paper's 0.7 m/s^2 is less than the collision term's U_safe, which it then cannot undo: on rings
  # of 6 or 8 and complete graphs of 6 or 8 some starts deadlock (formation tails up to 31 m). U_trac = U_safe,
  # the rule of docs/large-swarms.md: no deadlock on any of them, the same tails, settled 7 s sooner.
  u_max: 1.0                    # U_trac, m/s^2
  # The vector-field term of the paper's experiments, with the yield (docs/algorithm.md): without it the
  # unconverged start sends all four through one point (0.006 m apart at t = 2.8 s, seed 2).
  collision: {k1: 30, k2: 5, d_safe: 2.5, u_max: 1.0, yield_distance: 1.0}
  setpoint: acceleration
sensors:
  odometry_noise: 0.01          # std, m per step (R_i = 1e-4 I)
  range_noise: 0.01             # std, m
  target_noise: 0.01            # std, m
  camera_fov_deg: 90
world:
  process_noise: 0.001          # Q_i
metrics: {tail_fraction: 0.25, settle_threshold: 0.4}
