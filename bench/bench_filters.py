"""Online vs offline filtering on the same simulated data: RMSE and the delay each filter adds.

The paper low-pass filters with a zero-phase Butterworth, which needs the future. A device can
only filter causally, and a causal filter's delay at the movement frequency turns into error.
This runs the within-trial protocol with each filter on the same trials, and the stream
protocol (the device's) with the causal ones.

    python -m bench.bench_filters
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from bench import parse_no_options
from firmware_py.estimation.estimator import EstimatorConfig
from firmware_py.estimation.filters import FilterConfig, delay_s
from firmware_py.estimation.protocols import stream, within_trial
from firmware_py.estimation.tracking import TrackerConfig
from sonojoint.simulation import simulated_session

FILTERS = [
    FilterConfig("zerophase", 3.0, 4),
    FilterConfig("none"),
    FilterConfig("causal", 3.0, 4),
    FilterConfig("causal", 8.0, 2),
]


def run(
    n_trials: int = 3, n_cycles: int = 6, size_px: int = 256, points: int = 400
) -> dict[str, Any]:
    session = simulated_session(n_trials, 0, n_cycles, size_px)
    tracker = dataclasses.replace(TrackerConfig(), max_corners=points)
    rows: list[dict[str, Any]] = []
    for f in FILTERS:
        paper = within_trial(session, EstimatorConfig(tracker=tracker), 4.0, f)
        row: dict[str, Any] = {
            "filter": f.describe(),
            "delay_ms_at_0.25Hz": 1000 * delay_s(f, 63.0, 0.25),
            "within_trial_rmse_deg": paper.rmse_deg,
            "within_trial_rmse_sd_deg": paper.rmse_sd_deg,
        }
        if f.kind != "zerophase":
            online, _ = stream(session, 1, EstimatorConfig(tracker=tracker, filter=f))
            row["stream_rmse_deg"] = online.rmse_deg
        rows.append(row)
    return {
        "setup": f"{n_trials} trials x {n_cycles} cycles, {size_px} px, {points} points",
        "rows": rows,
    }


def main(argv: Sequence[str] | None = None) -> None:
    parse_no_options("python -m bench.bench_filters", __doc__, argv)
    result = run()
    print(f"online vs offline filtering ({result['setup']})")
    print(f"{'filter':<36} {'delay ms':>8} {'within-trial':>16} {'stream':>8}")
    for row in result["rows"]:
        within = f"{row['within_trial_rmse_deg']:.2f} +/- {row['within_trial_rmse_sd_deg']:.2f}"
        online = f"{row['stream_rmse_deg']:.2f}" if "stream_rmse_deg" in row else "n/a"
        print(f"{row['filter']:<36} {row['delay_ms_at_0.25Hz']:>8.1f} {within:>16} {online:>8}")


if __name__ == "__main__":
    main()
