"""The simulated world for swarmctl: vehicles, a ground target and the sensors that see them.

It keeps the ground truth (for the metrics) and hands the agents only what their sensors give:
odometry deltas in private frames, UWB ranges to graph neighbours, and the camera's relative
measurement of the target when it is visible. The PX4-compatible MAVLink front-end lives in
:mod:`sitl.mavlink`.
"""
