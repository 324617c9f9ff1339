"""The run directory: what a run writes as it goes (:mod:`.writer`) and reads back (:mod:`.reader`).

Layout (every file is written incrementally; ``metrics.json`` comes last and marks a complete run):

- ``mission.yaml`` and ``vehicles/<profile>.yaml``: the resolved mission, runnable again;
- ``timeseries.csv``: one row per control step (:func:`.writer.timeseries_table`);
- ``events.jsonl``: every state change, failsafe and warning, with sim and wall time;
- ``dashboard.rrd``: the rerun recording; ``figures/``: the paper-style PNGs;
- ``vehicle<i>.tlog``: the MAVLink traffic of each vehicle (``fly``);
- ``metrics.json``: the summary, written at the end.
"""

from .reader import RunData, load_run
from .writer import OutputFailures, RunWriter

__all__ = ["OutputFailures", "RunData", "RunWriter", "load_run"]
