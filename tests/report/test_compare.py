"""The text reports: one run (complete or cut short) and several side by side."""

from __future__ import annotations

import re
from pathlib import Path

from swarmctl.report import LABELS, metrics_lines
from swarmctl.report.compare import compare_lines, report_lines
from swarmctl.rundir import load_run


def test_report_of_a_complete_run_is_metrics_lines(occ_run: Path) -> None:
    run = load_run(occ_run)
    assert run.complete
    assert report_lines(run) == metrics_lines(run.metrics)


def test_report_of_a_cut_short_run(partial_run: Path) -> None:
    run = load_run(partial_run)
    lines = report_lines(run)
    assert "cut short" in lines[0]
    text = "\n".join(lines)
    for label in LABELS.values():
        assert label in text
    assert "min separation" in text


def test_compare_two_seeds(occ_run: Path, occ_run_seed2: Path) -> None:
    runs = [load_run(occ_run), load_run(occ_run_seed2)]
    lines = compare_lines(runs, ["seed-1", "seed-2"])
    assert "seed-1" in lines[0] and "seed-2" in lines[0]
    width = len(lines[0])
    assert all(len(line) == width for line in lines), "columns are not aligned"
    row = next(line for line in lines if line.startswith(f"{LABELS['relative_localization']} tail mean"))
    a, b = re.findall(r"\d+\.\d+", row)
    assert a != b
    seeds = next(line for line in lines if line.startswith("seed "))
    assert seeds.split()[-2:] == ["1", "2"]
    status = next(line for line in lines if line.startswith("status"))
    assert status.split()[-2:] == ["complete", "complete"]


def test_compare_marks_a_cut_short_run(occ_run: Path, partial_run: Path) -> None:
    lines = compare_lines([load_run(occ_run), load_run(partial_run)], ["full", "killed"])
    status = next(line for line in lines if line.startswith("status"))
    assert "cut short at" in status
