"""swarmctl: enclose and track a moving target with a swarm, using only relative measurements."""

import os as _os

# The compiled agents of a large batch run on OpenMP threads (numba's omp layer). By default GNU OpenMP
# spins for a while after each parallel step: in lockstep that spinning took the core the emulator was
# waiting for (n = 64: 26 instead of 15 ms of swarmctl CPU a step). Sleeping costs a wake-up of some
# microseconds. Set before OpenMP loads; an explicit OMP_WAIT_POLICY wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
__all__ = ["__version__"]
