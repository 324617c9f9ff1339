# Sixty-four quadrotors enclose and track a target moving at a constant 1 m/s (track.yaml scaled to n = 64).
# The same rules as missions/swarm16.yaml, applied to n = 64; the study, with the measurements, is
# docs/large-swarms.md. Flown headless in the tests; over MAVLink (lockstep, about 75 s of wall time) it
# belongs in the benchmark.
name: swarm64
seed: 1
duration: 120                   # s: settles in 15-18 s (seeds 1-6); the tail is the last 30 s
period: 0.1                     # T, s
vehicles:
  profile: generic_quad         # max_speed 10 m/s, max_accel 5 m/s^2
  count: 64
  # An 8 x 8 take-off grid, 4 m apart, over the target's start, shifted 1.5 m in x so that no two
  # vehicles have the same bearing from the target (phase_init bearing: each its own phase).
  initial_positions: [[-15.5, -14], [-11.5, -14], [-7.5, -14], [-3.5, -14], [0.5, -14], [4.5, -14], [8.5, -14], [12.5, -14],
                      [-15.5, -10], [-11.5, -10], [-7.5, -10], [-3.5, -10], [0.5, -10], [4.5, -10], [8.5, -10], [12.5, -10],
                      [-15.5, -6], [-11.5, -6], [-7.5, -6], [-3.5, -6], [0.5, -6], [4.5, -6], [8.5, -6], [12.5, -6],
                      [-15.5, -2], [-11.5, -2], [-7.5, -2], [-3.5, -2], [0.5, -2], [4.5, -2], [8.5, -2], [12.5, -2],
                      [-15.5, 2], [-11.5, 2], [-7.5, 2], [-3.5, 2], [0.5, 2], [4.5, 2], [8.5, 2], [12.5, 2],
                      [-15.5, 6], [-11.5, 6], [-7.5, 6], [-3.5, 6], [0.5, 6], [4.5, 6], [8.5, 6], [12.5, 6],
                      [-15.5, 10], [-11.5, 10], [-7.5, 10], [-3.5, 10], [0.5, 10], [4.5, 10], [8.5, 10], [12.5, 10],
                      [-15.5, 14], [-11.5, 14], [-7.5, 14], [-3.5, 14], [0.5, 14], [4.5, 14], [8.5, 14], [12.5, 14]]
  altitude: 60                  # m: the 90 deg camera sees 60 m around: rho plus the transient's overshoot
topology:
  # Circulant with offsets 1, 4 and 25: degree 6, diameter 4, the smallest diameter of any degree-6
  # circulant of 64 (the offsets 1, 2 of benchmarks/bench_headless.py: 16, more than the 10 steps of
  # formation.phase_max_age, so no agent would know every phase). Any 4 vehicles can be lost and the
  # graph stays connected, so the bypass edges are not needed: rewire: false runs the headless step in
  # 0.6 of the time (6 slots per agent instead of 22).
  kind: circulant
  offsets: [1, 4, 25]
  weight: 0.3333                # a_ij, the paper's
  target_weight: 0.3333         # a_i0, the paper's (sets the slowest mode: lambda_1 = a_i0)
  rewire: false
target:
  initial_position: [0, 0]
  motion: {kind: constant_velocity, velocity: [1, 0]}
formation:
  # rho: neighbours on the circle 2 rho sin(pi/n) = 4.71 m apart, 1.57 d_safe of the collision term
  # (the rule of swarm16.yaml: closer, a vehicle out of order cannot pass the others to its slot).
  radius: 48                    # rho, m
  # v_c = 2 rho sin(dtheta/2) / T = 4.0 m/s; the vehicles need v_0 + v_c = 5 m/s of their 10 m/s.
  phase_step: 0.00833           # delta theta, rad per step
  # (n-1) a T = 0.1 as in swarm16.yaml: a = 1/63. The default (topology.weight = 1/3) gives
  # 2 n a T = 4.3 > 2: the even spread is unstable (2 of 3 seeds never settle, formation 9.5 m).
  phase_weight: 0.015873
  # The separation this mission promises (and the desired-position monitor's threshold); the collision
  # field acts from 3 m: closest 2.38-2.77 m over seeds 1-6 (2.75 m over MAVLink).
  safe_distance: 2.0            # m
estimator:
  # forgetting: 1 - delta theta / 1.5, a memory of 180 steps over which delta_ij turns 1.5 rad (the
  # paper's 0.9: RLSE error 22 m, formation 2.4 m).
  rlse: {forgetting: 0.9944, gamma0: 1.0}
  # consensus_gain: 0.1 x 2 / degree (degree 6).
  dkf: {consensus_gain: 0.0333, p0: 1.0, target_process_noise: 0.04, vehicle_process_noise: 0.001}
controller:
  kp: 0.9                       # the paper's
  kv: 1.0                       # as swarm16.yaml; Theorem 2's exact bound here is 2 / (lambda_n T) + kp T / 2 = 5.1
  u_max: 2.0                    # U_trac, m/s^2, as swarm16.yaml
  setpoint: acceleration
  collision: {k1: 30, k2: 9, d_safe: 3.0, u_max: 2.0, yield_distance: 1.0}
sensors:
  odometry_noise: 0.01          # std, m per step (R_i = 1e-4 I)
  range_noise: 0.01             # std, m
  target_noise: 0.01            # std, m
  camera_fov_deg: 90
world:
  process_noise: 0.001          # Q_i
metrics: {tail_fraction: 0.25}  # settle threshold: 0.1 rho = 4.8 m
safety:
  hard_separation: 1.0          # m: emergency stop (all hold, then land); never reached
