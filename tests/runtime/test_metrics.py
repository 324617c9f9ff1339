"""Settle times: the first time after which an error stays below its threshold, for long enough to count."""

from __future__ import annotations

import numpy as np

from swarmctl.runtime.metrics import settle_time, summarize


def test_settle_time_is_the_end_of_the_last_excursion_and_needs_the_tail_window() -> None:
    s = np.concatenate([np.full(50, 1.0), np.full(40, 0.1), [0.6], np.full(109, 0.1)])  # 200 steps
    assert settle_time(s, 0.5, 0.1) == 9.1  # after the excursion at step 90
    assert settle_time(s, 0.5, 0.1, hold_steps=109) == 9.1
    assert settle_time(s, 0.5, 0.1, hold_steps=110) is None  # below only for the last 109 steps
    assert settle_time(np.full(10, 0.1), 0.5, 0.1, hold_steps=5) == 0.0
    assert settle_time(np.r_[np.full(9, 0.1), 1.0], 0.5, 0.1) is None  # above at the very end


def test_the_lagging_series_settle_against_the_threshold_plus_the_lag() -> None:
    steps = 400
    t = np.arange(steps)
    near = 0.3 + 0.05 * np.sin(t)  # a varying target's tracking error: 0.25-0.35 m for ever
    series = {name: near.copy() for name in ("tracking", "relative_localization", "target_position",
                                             "target_velocity", "formation")}
    series["min_separation"] = np.full(steps, 5.0)
    out = summarize(series, tail_fraction=0.25, settle_threshold=0.2, period_s=0.1, lag_m=0.2)
    e = out["errors"]
    assert out["lag_bound_m"] == 0.2
    assert e["tracking"]["settle_s"] == 0.0 and e["formation"]["settle_s"] == 0.0
    assert e["tracking"]["settle_threshold"] == 0.4 and e["target_position"]["settle_threshold"] == 0.2
    assert e["target_position"]["settle_s"] is None  # the estimation series get no lag allowance
    unknown = summarize(series, tail_fraction=0.25, settle_threshold=0.2, period_s=0.1, lag_m=None)
    assert unknown["lag_bound_m"] is None and unknown["errors"]["tracking"]["settle_s"] is None
