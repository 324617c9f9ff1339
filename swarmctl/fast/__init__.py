"""A compiled twin of :mod:`swarmctl.core.agent` for small swarms (optional: ``pip install 'swarmctl[fast]'``).

For a handful of vehicles the numpy core spends its time dispatching a few hundred tiny array
operations per step, not computing. :mod:`.kernel` runs the same equations as explicit loops compiled
by numba, with the same inputs and outputs (tests/fast/test_kernel.py checks them against the core).
The numpy core stays the reference and the one a companion computer runs.
"""

from __future__ import annotations

from types import ModuleType


def engine(name: str = "auto") -> ModuleType:
    """The module whose ``init/prepare/update`` run the agents: ``numpy``, ``compiled`` or ``auto``.

    ``auto`` takes the compiled kernel when numba is installed, else the numpy core.
    """
    from ..core import agent

    if name == "numpy":
        return agent
    try:
        from . import kernel
    except ImportError:
        if name == "compiled":
            raise
        return agent
    return kernel
