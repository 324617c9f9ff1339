"""swarmctl: enclose and track a moving target with a swarm, using only relative measurements."""

__version__ = "0.1.0"
__all__ = ["__version__"]
