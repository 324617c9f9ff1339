"""How long ``swarmctl check`` takes on a large mission: n = 4096 on the rules of docs/large-swarms.md (a
valid mission, every derived quantity printed) and n = 4096 on a ring (refused: its relayed phases are too
old), each the wall time of the whole command in a fresh process, best of three.

Run: ``python benchmarks/bench_check.py``. Prints the figures; asserts nothing.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_headless import scaled_mission  # noqa: E402


def timed(path: Path) -> tuple[float, int]:
    """(best wall time of three, s; exit status) of ``swarmctl check path``."""
    best, code = float("inf"), 0
    for _ in range(3):
        t0 = time.perf_counter()
        code = subprocess.run([sys.executable, "-m", "swarmctl", "check", str(path)], capture_output=True).returncode
        best = min(best, time.perf_counter() - t0)
    return best, code


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        valid = scaled_mission(4096, Path(tmp))
        doc = yaml.safe_load((ROOT / "missions" / "track.yaml").read_text())
        doc["vehicles"].update(count=4096, initial_positions=[[4.0 * (i % 64), 4.0 * (i // 64) + 0.5]
                                                               for i in range(4096)])
        ring = Path(tmp) / "ring4096.yaml"
        ring.write_text(yaml.safe_dump(doc))
        for name, path in (("4096, large-swarm rules (valid)", valid), ("4096 on a ring (refused)", ring)):
            wall, code = timed(path)
            print(f"swarmctl check, n = {name}: {wall:.2f} s, exit {code}, file {path.stat().st_size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
