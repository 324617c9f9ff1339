"""The emulator's Crazyflie personality as a child process of ``swarmctl fly`` (``python -m sitl.crazyflie``).

As :mod:`.sitl_child` does for the MAVLink emulator: a mission copy, a port block chosen at random
in 20000-32000 (the vehicles answer CRTP on ``base + i``, their sensor feeds go to ``base + 100 + i``,
which the links bind before the child starts), the ground truth written by the child when its standard
input closes, and a child in its own session that never outlives ``fly``. The links are cflib's
(:class:`swarmctl.link.crazyflie.CrazyflieLink`), connected once the child printed its vehicles; the
child runs on the wall clock (cflib has no lockstep).
"""

from __future__ import annotations

import os
import random
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..config.loader import LoadedMission
from ..errors import LinkError
from ..link.crazyflie import FEED_OFFSET, CrazyflieLink, CrazyflieSettings, close_links, connect_links, make_links
from .sitl_child import PORT_RANGE, EmulatorProcess, _free


class CrazyflieProcess(EmulatorProcess):
    """Start, watch and stop the Crazyflie personality for a mission (the rest as :class:`EmulatorProcess`)."""

    def __init__(
        self,
        loaded: LoadedMission,
        work_dir: Path,
        *,
        rng: random.Random | None = None,
        settings: CrazyflieSettings | None = None,
    ) -> None:
        super().__init__(loaded, work_dir, lockstep=False, rng=rng)
        self.settings = settings
        self.links: list[CrazyflieLink] = []

    def start(
        self,
        make_link: Any = None,
        attempts: int = 8,
        *,
        run_dir: Path | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> list[CrazyflieLink]:  # type: ignore[override]
        """Bind the feeds, start the child, connect cflib to every vehicle; returns the links (a tlog
        per vehicle in ``run_dir``). ``make_link`` is unused (the links are cflib's)."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        mission = self._mission_copy()
        n = self.n
        last_error = "no free port block"
        for _ in range(attempts):
            base = self.rng.randrange(PORT_RANGE[0], PORT_RANGE[1] - FEED_OFFSET - n)
            if not all(_free(base + i) for i in range(n)):
                continue
            targets = [
                (f"udp://127.0.0.1:{base + i}", i + 1, f"udpin:127.0.0.1:{base + FEED_OFFSET + i}") for i in range(n)
            ]
            try:
                links = make_links(targets, run_dir, wall_clock, self.settings)
            except LinkError as exc:
                last_error = str(exc)
                continue
            try:
                if not self._launch(mission, base):
                    last_error = self._log_tail()
                    for link in links:
                        link.close()
                    continue
                self.base_port = base
                connect_links(links)  # closes every link if one fails
                self.links = links
                return links
            except BaseException:
                for link in links:
                    link.close()
                self.stop(timeout_s=2.0)
                raise
        raise LinkError(f"cannot start the Crazyflie personality: {last_error}")

    def stop(self, timeout_s: float = 10.0, pump: Callable[[], None] | None = None) -> None:
        """Close the links first (a vehicle still in the air lands; cflib must not outlive the vehicles it
        talks to), then the child."""
        close_links(self.links)
        super().stop(timeout_s, pump)

    def _command(self, mission: Path, base: int) -> tuple[list[str], dict[str, str]]:
        cmd = [
            sys.executable,
            "-m",
            "sitl.crazyflie",
            "--mission",
            str(mission),
            "--base-port",
            str(base),
            "--feed-port",
            str(base + FEED_OFFSET),
            "--truth",
            str(self.truth_path),
            "--exit-with-parent",
        ]
        return cmd, dict(os.environ)
