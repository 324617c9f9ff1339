# Sixteen quadrotors enclose and track a target moving at a constant 1 m/s (track.yaml scaled to n = 16).
# Every value that differs from track.yaml follows from n; the study behind them, with the measurements
# and the rules for any n, is docs/large-swarms.md.
name: swarm16
seed: 1
duration: 80                    # s: settles in 9-11 s (seeds 1-10); the tail is the last 20 s
period: 0.1                     # T, s
vehicles:
  profile: generic_quad         # max_speed 10 m/s, max_accel 5 m/s^2
  count: 16
  # A 4 x 4 take-off grid, 4 m apart, over the target's start. The grid is shifted 1.5 m in y so that
  # no two vehicles have the same bearing from the target: phase_init bearing gives each its own phase
  # (on a grid centred on the target an inner and a corner vehicle share a diagonal and a phase).
  initial_positions: [[-6, -7.5], [-2, -7.5], [2, -7.5], [6, -7.5],
                      [-6, -3.5], [-2, -3.5], [2, -3.5], [6, -3.5],
                      [-6, 0.5], [-2, 0.5], [2, 0.5], [6, 0.5],
                      [-6, 4.5], [-2, 4.5], [2, 4.5], [6, 4.5]]
  altitude: 20                  # m: the 90 deg camera sees 20 m around: rho plus the transient's overshoot
topology:
  # Circulant with offsets 1 and 6: degree 4 (as cheap as offsets 1, 2) but diameter 3 instead of 4
  # (a ring: 8). A relayed phase is at most 3 steps old, far inside formation.phase_max_age (10 steps).
  # Any 3 vehicles can be lost and the graph stays connected, so the bypass edges are not needed:
  # rewire: false saves a third of the headless step (4 slots per agent instead of 10).
  kind: circulant
  offsets: [1, 6]
  weight: 0.3333                # a_ij, the paper's
  target_weight: 0.3333         # a_i0, the paper's (sets the slowest mode: lambda_1 = a_i0)
  rewire: false
target:
  initial_position: [0, 0]
  motion: {kind: constant_velocity, velocity: [1, 0]}
formation:
  # rho: neighbours on the circle 2 rho sin(pi/n) = 4.68 m apart, 1.56 d_safe of the collision term.
  # Closer, a vehicle cannot pass another on the circle (the yield stops it), and one that arrives out of
  # order is stuck off its slot: rho = 10 (3.90 m, 1.30 d_safe) deadlocked in 8 of 60 runs (6 starts,
  # 10 seeds), rho = 12 in none.
  radius: 12                    # rho, m
  # v_c = 2 rho sin(dtheta/2) / T = 3.0 m/s; the vehicles need v_0 + v_c = 4 m/s of their 10 m/s.
  phase_step: 0.025             # delta theta, rad per step
  # Stability of the discrete oscillator at the even spread: every mode decays by 1 - 2 n a T per step
  # (paper's gains), and with the relay's delays it is stable whatever they are if 2 (n-1) a T < 1.
  # a = 0.1 / ((n-1) T) = 1/15 keeps (n-1) a T = 0.1, the paper's own point (n = 4, a = 1/3).
  phase_weight: 0.0667
  # The separation this mission promises (and the desired-position monitor's threshold). The collision
  # field acts only inside its d_safe (3 m), so vehicles do come inside it: closest 2.90-2.97 m over
  # seeds 1-10 (2.99 m over MAVLink). Without the collision term: 0.02 m.
  safe_distance: 2.0            # m
estimator:
  # forgetting: the regressor delta_ij turns by delta theta per step; a memory 1/(1-beta) = 60 steps
  # spans 1.5 rad of it (beta = 1 - delta theta / 1.5). The paper's 0.9 spans 0.25 rad here: RLSE
  # error 1.9 m instead of 0.35 m, target velocity 0.7 m/s instead of 0.2 m/s.
  rlse: {forgetting: 0.983, gamma0: 1.0}
  # consensus_gain: epsilon is summed over the neighbours, so it is scaled by 2 / degree from the
  # paper's ring (0.1 x 2/4): epsilon x degree <= 0.2 is stable, 0.25 is not (noise-free, the target
  # velocity error grows to 7 m/s; with 0.1 x 4 = 0.4 to 16 m/s).
  dkf: {consensus_gain: 0.05, p0: 1.0, target_process_noise: 0.04, vehicle_process_noise: 0.001}
controller:
  kp: 0.9                       # the paper's
  # kv: the slowest mode (lambda_1 = a_i0 = 1/3) has damping kv sqrt(lambda_1) / (2 sqrt(kp)) = 0.30
  # instead of the paper's 0.15, so vehicles do not overshoot the circle into each other (with 0.5:
  # settles in 47 s, formation 0.39 m).
  # Theorem 2's exact bound here is 2 / (lambda_n T) + kp T / 2 = 7.3.
  kv: 1.0
  # u_max: with the paper's 0.7 m/s^2 the tracking term cannot undo the collision term's pushes
  # (U_safe = 2 m/s^2, up to max_accel with the yield): the vehicles loop 20-40 m out and none of 5 seeds
  # settles (formation up to 15 m).
  u_max: 2.0                    # U_trac, m/s^2
  setpoint: acceleration
  # The collision term: the field acts within d_safe = 3 m (k2 = d_safe^2: saturated at U_safe there),
  # the yield over all of it (yield_distance 1).
  collision: {k1: 30, k2: 9, d_safe: 3.0, u_max: 2.0, yield_distance: 1.0}
sensors:
  odometry_noise: 0.01          # std, m per step (R_i = 1e-4 I)
  range_noise: 0.01             # std, m
  target_noise: 0.01            # std, m
  camera_fov_deg: 90
world:
  process_noise: 0.001          # Q_i
metrics: {tail_fraction: 0.25}  # settle threshold: 0.1 rho = 1 m
safety:
  hard_separation: 1.0          # m: emergency stop (all hold, then land); never reached (closest 2.90 m)
