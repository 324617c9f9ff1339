"""Renderings of a mission and of its runs: terminal text (:mod:`.text`, :mod:`.compare`) and the
paper-style figures (:mod:`.figures`, which imports matplotlib and is therefore not imported here).
"""

from .text import LABELS, check_lines, fly_lines, metrics_lines

__all__ = ["LABELS", "check_lines", "fly_lines", "metrics_lines"]
