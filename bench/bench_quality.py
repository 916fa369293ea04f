"""Does the angle frame's quality say which estimates are worse? Measured on the real splits.

For each of the 12 real baxter-mg splits (`baseline_paper --more-splits`, native ROI, the
default `EstimatorConfig`), the stream protocol: calibrate, then estimate the test clips frame
by frame with `Estimator.step`, keeping each frame's `Quality` (firmware_py/estimation/
quality.py) and its absolute error against the measured angle. Per split:

- Spearman's rank correlation between the error and the overall quality and each of its three
  shares (points, residual, range): negative means lower quality, larger error;
- the RMSE of the tenth of frames with the lowest quality against that of the rest.

Not a test: nothing is asserted. docs/can.md "Quality" quotes the result.

Run: ``python -m bench.bench_quality [--quick]``. About a minute on an idle machine.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from bench.bench_pipeline import (
    MORE_SPLITS,
    PASSIVE,
    SPLITS,
    Split,
    calibrate,
    load_split,
    machine,
    note,
    table,
)
from firmware_py.estimation.estimator import EstimatorConfig

PARTS = ("overall", "points", "residual", "range")
LOW_SHARE = 0.1  # the frames of lowest quality compared with the rest


def one_split(split: Split) -> dict[str, Any]:
    """Each test frame's quality and absolute error, summarised."""
    recordings = load_split(split, None)
    estimator = calibrate(recordings[: len(split.calibrate)], EstimatorConfig())
    quality: list[tuple[float, float, float, float]] = []
    errors: list[float] = []
    for recording in recordings[len(split.calibrate) :]:
        for frame, t, angle in zip(
            recording.images, recording.t_s, recording.angle_deg, strict=True
        ):
            estimate = estimator.step(frame, float(t))
            q = estimate.quality
            if q is None:
                raise RuntimeError("the calibration gave no quality reference")
            quality.append((q.overall, q.points, q.residual, q.range))
            errors.append(abs(estimate.angle_deg - float(angle)))
    parts = np.asarray(quality)
    error = np.asarray(errors)
    low = parts[:, 0] <= np.quantile(parts[:, 0], LOW_SHARE)
    return {
        "frames": len(error),
        "rmse_deg": float(np.sqrt(np.mean(error**2))),
        "spearman": {
            name: float(spearmanr(parts[:, i], error).statistic) for i, name in enumerate(PARTS)
        },
        "quality_mean": float(parts[:, 0].mean()),
        "low_tenth_rmse_deg": float(np.sqrt(np.mean(error[low] ** 2))),
        "rest_rmse_deg": float(np.sqrt(np.mean(error[~low] ** 2))),
    }


def run(splits: Sequence[Split] = (*SPLITS, *MORE_SPLITS)) -> dict[str, Any]:
    before = machine()
    start = time.perf_counter()
    results = {}
    for split in splits:
        note(f"bench_quality: {split.name}")
        results[split.name] = one_split(split)
    return {
        "splits": results,
        "machine_before": before,
        "elapsed_s": time.perf_counter() - start,
    }


def report(result: dict[str, Any]) -> None:
    splits = result["splits"]
    rows = [
        [
            name,
            f"{r['rmse_deg']:.2f}",
            f"{r['quality_mean']:.2f}",
            *(f"{r['spearman'][p]:+.2f}" for p in PARTS),
            f"{r['low_tenth_rmse_deg']:.2f} / {r['rest_rmse_deg']:.2f}",
        ]
        for name, r in splits.items()
    ]
    print("\nQuality against the frame's absolute error, stream protocol, test clips (native ROI)")
    print(
        table(
            [
                "split",
                "RMSE",
                "quality",
                *(f"rho {p}" for p in PARTS),
                "RMSE lowest tenth / rest",
            ],
            rows,
        )
    )
    negative = sum(r["spearman"]["overall"] < 0 for r in splits.values())
    larger = sum(r["low_tenth_rmse_deg"] > r["rest_rmse_deg"] for r in splits.values())
    print(
        f"overall quality rank-correlated negatively with the error on {negative} of "
        f"{len(splits)} splits; the lowest tenth's RMSE larger than the rest's on {larger}; "
        f"took {result['elapsed_s']:.0f} s"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_quality",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="the passive split only")
    args = parser.parse_args(argv)
    report(run((PASSIVE,) if args.quick else (*SPLITS, *MORE_SPLITS)))


if __name__ == "__main__":
    main()
