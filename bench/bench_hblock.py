"""h-block cross-validation (the calibration's ``lam="auto"``) at the sizes calibrations have.

``train`` and the wizard choose lambda by h-block CV (a movement period held out, one more
withheld on each side: 252-frame blocks and gaps at 63 Hz, docs/ridge.md), so its time is the
wait at the end of a calibration. Timed on ``bench_ridge.realistic_data`` of three calibration
sizes, against the plain primal solve of the same data in the same run (``bench_ridge``'s
baseline):

- ``fit_ridge(X, y, "auto", criterion="block", ...)``, the whole fit as the calibration calls it;
- its two exact routes for the held-out residuals alone, on one spectrum (``block_squares``
  with ``route="woodbury"`` and ``"refit"``), to show that "auto" takes the cheaper;
- the Woodbury route as it was before the tiles were shared (``per_span_woodbury``: each span's
  m x m matrix from its own rows), so that the gain is measured in the same run.

Every route gives the same curve (the largest relative difference is printed). Run:
``python -m bench.bench_hblock [--repeats N]`` (about 3 minutes a repeat on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from firmware_py.estimation.ridge import fit_ridge
from firmware_py.estimation.ridge_cv import (
    Spectrum,
    block_squares,
    cheaper_block_route,
    check_blocks,
)

from .bench_ridge import Arr, plain_cholesky, realistic_data

# One 60 s trial at 400 points, the same at 1000 points, two trials at 1000 points.
CASES = ((3780, 800), (3780, 1800), (7560, 1800))
BLOCK_FRAMES = GAP_FRAMES = 252  # the guided movement's 4 s period at 63 Hz
LAMBDAS = np.logspace(-2, 5, 25)  # fit_ridge's default grid


def per_span_woodbury(
    spec: Spectrum, resid: Arr, phi: Arr, blocks: list[tuple[slice, slice]]
) -> Arr:
    """The Woodbury route as it was: every span's (I - H_SS) from its own rows, per lambda."""
    n = resid.shape[0]
    sq = np.zeros(phi.shape[1])
    for span, part in blocks:
        rows = spec.rows[span]
        h_ss = (rows[None] * phi.T[:, None, :]) @ rows.T[None]  # (lambdas, m, m)
        m = rows.shape[0]
        e = np.linalg.solve(np.eye(m) - (h_ss + 1.0 / n), resid[span].T[..., None])
        sq += np.sum(e[:, part, 0] ** 2, axis=1)
    return sq


def _timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def time_case(n: int, p: int, repeats: int, seed: int) -> dict[str, Any]:
    """Median times of each contender on one calibration size, interleaved."""
    X, y = realistic_data(n, p, np.random.default_rng(seed))
    Z = X - X.mean(axis=0)
    Z /= Z.std(axis=0)
    t = (y - y.mean()) / y.std()
    spec = Spectrum.of(Z, t, kernel=False)
    phi = spec.phi(LAMBDAS)
    resid = t[:, None] - spec.rows @ (spec.proj[:, None] * phi)
    blocks = check_blocks(n, BLOCK_FRAMES, GAP_FRAMES)
    contenders: dict[str, Callable[[], Any]] = {
        "plain_cholesky_s": lambda: plain_cholesky(X, y),
        "fit_hblock_s": lambda: fit_ridge(
            X, y, "auto", criterion="block", block_frames=BLOCK_FRAMES, gap_frames=GAP_FRAMES
        ),
        "woodbury_s": lambda: block_squares(spec, t, resid, phi, LAMBDAS, blocks, "woodbury"),
        "refit_s": lambda: block_squares(spec, t, resid, phi, LAMBDAS, blocks, "refit"),
        "per_span_woodbury_s": lambda: per_span_woodbury(spec, resid, phi, blocks),
    }
    times: dict[str, list[float]] = {k: [] for k in contenders}
    outputs: dict[str, Any] = {}
    for _ in range(repeats):
        for name, fn in contenders.items():
            seconds, outputs[name] = _timed(fn)
            times[name].append(seconds)
    median = {k: float(np.median(v)) for k, v in times.items()}
    curves = [outputs[k] for k in ("woodbury_s", "refit_s", "per_span_woodbury_s")]
    return {
        **median,
        "ratio_fit_hblock": median["fit_hblock_s"] / median["plain_cholesky_s"],
        "lam": outputs["fit_hblock_s"].lam,
        "auto_route": cheaper_block_route(spec, LAMBDAS.size, blocks),
        "faster_route": "woodbury" if median["woodbury_s"] <= median["refit_s"] else "refit",
        "curves_max_rel_diff": float(max(np.max(np.abs(c / curves[0] - 1.0)) for c in curves)),
        "gain_over_per_span": median["per_span_woodbury_s"] / median["woodbury_s"],
    }


def run(repeats: int = 1, seed: int = 0) -> dict[str, Any]:
    """Every case of CASES (`time_case`), with the machine's load and BLAS threads."""
    load_before = os.getloadavg()[0]
    cases = {f"{n}x{p}": time_case(n, p, repeats, seed) for n, p in CASES}
    return {
        "cases": cases,
        "repeats": repeats,
        "load_avg": (load_before, os.getloadavg()[0]),
        "cpus": os.cpu_count(),
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
    }


def report(result: dict[str, Any]) -> None:
    head = (
        f"{'frames x features':<18} {'base s':>7} {'fit s':>7} {'fit/base':>8} {'lambda':>7} "
        f"{'woodbury s':>10} {'refit s':>8} {'before s':>8} {'gain':>5} {'max rel diff':>12}"
    )
    print("h-block CV (252-frame blocks and gaps, 25 lambdas); before: one m x m per span")
    print(head)
    print("-" * len(head))
    for name, c in result["cases"].items():
        print(
            f"{name:<18} {c['plain_cholesky_s']:>7.3f} {c['fit_hblock_s']:>7.2f} "
            f"{c['ratio_fit_hblock']:>7.1f}x {c['lam']:>7.3g} {c['woodbury_s']:>10.2f} "
            f"{c['refit_s']:>8.2f} {c['auto_route']:>10} {c['per_span_woodbury_s']:>8.2f} "
            f"{c['gain_over_per_span']:>4.1f}x {c['curves_max_rel_diff']:>12.1e}"
        )
    lo, hi = result["load_avg"]
    print(
        f"median of {result['repeats']} interleaved repeats; load average {lo:.2f} -> {hi:.2f} "
        f"on {result['cpus']} CPUs; OPENBLAS_NUM_THREADS={result['openblas_threads']}"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.bench_hblock",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--repeats", type=int, default=1, help="timing repeats (1)")
    parser.add_argument("--seed", type=int, default=0, help="data seed (0)")
    args = parser.parse_args(argv)
    report(run(args.repeats, args.seed))


if __name__ == "__main__":
    main()
