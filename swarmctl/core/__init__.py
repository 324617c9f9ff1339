"""The pipeline of the paper, pure numpy: no I/O, no clocks, no global random state.

One module per stage of the block diagram:

- :mod:`.graph`               sensing/communication graph, Laplacian, Assumption 1, Theorem 2
- :mod:`.relative_localization`  RLSE of relative positions between vehicles (eq. ``estimator``)
- :mod:`.target_filter`       distributed Kalman filter of the target (eqs. ``predictDKF``..``correctDKF``)
- :mod:`.pattern`             coupled-oscillator circular pattern (eqs. ``oscillator``, ``desired_*``)
- :mod:`.controller`          bounded consensus formation control (eq. ``formationtrackingcontrol``)
- :mod:`.messages`            what a vehicle sends its neighbours
- :mod:`.agent`               one vehicle's distributed agent (or a batch of them) chaining the stages
"""
