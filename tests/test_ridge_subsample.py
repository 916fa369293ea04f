"""Ridge lambda chosen on every k-th frame: exact on the subsample, one direct fit on all frames.

The references are the naive ones of test_ridge.py: brute-force refits on the subsample (each
left-out set re-centred on what remains, column scales those of all frames) at the subsample's
equivalent penalty lam * n_s / n, and np.linalg.solve on all frames at the chosen lambda.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.estimation.ridge import RidgeInputError, RidgeModel, fit_ridge
from firmware_py.estimation.ridge_cv import selection_stride

from .test_ridge import (
    Arr,
    direct_weights,
    heldout_mse,
    make_data,
    make_realistic,
    rel_err,
    standardize,
)

GRID = [0.05, 1.0, 30.0, 1e3, 1e5]
# 61 frames, select_frames 20: every 3rd frame, 21 of them. 12 features: the subsample is
# primal; 40: it is a kernel system while the fit on all frames stays primal; 90: both kernel.
SHAPES = [
    pytest.param(61, 12, id="primal"),
    pytest.param(61, 40, id="kernel-subsample"),
    pytest.param(61, 90, id="kernel"),
]


def subsample(X: Arr, y: Arr, stride: int) -> tuple[Arr, Arr, float]:
    """Rows of the full standardization, and the factor lam_s / lam = n_s / n."""
    Z, t = standardize(X, y)
    return Z[::stride], t[::stride], math.ceil(len(y) / stride) / len(y)


def test_stride_keeps_at_least_select_frames() -> None:
    assert selection_stride(3000, None) == 1
    assert selection_stride(799, 400) == 1  # fewer than twice: all frames
    assert selection_stride(800, 400) == 2
    assert selection_stride(3000, 400) == 7  # 429 frames
    for n in range(40, 400, 7):
        k = selection_stride(n, 20)
        assert 20 <= math.ceil(n / k) < 40 or (k == 1 and n < 40)


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_loo_and_gcv_curves_match_brute_force_on_the_subsample(n: int, p: int) -> None:
    X, y = make_data(n, p, seed=21)
    model = fit_ridge(X, y, "auto", lam_grid=GRID, select_frames=20)
    cv = model.cv
    assert cv is not None and cv.stride == 3 and cv.loo_mse_deg2 is not None
    assert np.array_equal(cv.lambdas, GRID)  # indexed by the full-data penalties
    Zs, ts, ratio = subsample(X, y, 3)
    n_s = len(ts)
    frames = [(np.array([i]), np.array([i])) for i in range(n_s)]
    brute = [heldout_mse(Zs, ts, lam * ratio, frames) * y.var() for lam in GRID]
    assert np.max(np.abs(cv.loo_mse_deg2 / brute - 1.0)) < 1e-8
    Zc = Zs - Zs.mean(0)
    for lam, gcv in zip(GRID, cv.gcv_mse_deg2, strict=True):
        H = np.full((n_s, n_s), 1.0 / n_s) + Zc @ np.linalg.solve(
            Zc.T @ Zc + lam * ratio * np.eye(p), Zc.T
        )
        r = ts - H @ ts
        assert abs(gcv / (np.mean(r**2) / (1.0 - np.trace(H) / n_s) ** 2 * y.var()) - 1) < 1e-8


@pytest.mark.parametrize(("n", "p"), SHAPES)
@pytest.mark.parametrize(("block", "gap", "block_s", "gap_s"), [(6, 0, 2, 0), (9, 4, 3, 2)])
def test_block_curve_matches_brute_force_on_the_subsample(
    n: int, p: int, block: int, gap: int, block_s: int, gap_s: int
) -> None:
    """Blocks and gaps count frames of the full stream: 6 -> 2 subsample frames, gap 4 -> 2."""
    X, y = make_data(n, p, seed=22)
    model = fit_ridge(
        X, y, "auto", criterion="block", block_frames=block, gap_frames=gap, lam_grid=GRID,
        select_frames=20,
    )  # fmt: skip
    cv = model.cv
    assert cv is not None and cv.stride == 3 and cv.block_mse_deg2 is not None
    Zs, ts, ratio = subsample(X, y, 3)
    n_s = len(ts)
    groups = [
        (np.arange(max(0, s - gap_s), min(n_s, s + block_s + gap_s)),
         np.arange(s, min(n_s, s + block_s)))
        for s in range(0, n_s, block_s)
    ]  # fmt: skip
    brute = [heldout_mse(Zs, ts, lam * ratio, groups) * y.var() for lam in GRID]
    assert np.max(np.abs(cv.block_mse_deg2 / brute - 1.0)) < 1e-8


@pytest.mark.parametrize(("n", "p"), SHAPES)
@pytest.mark.parametrize("criterion", ["loo", "gcv", "block"])
def test_the_chosen_lambda_is_fitted_on_all_frames(n: int, p: int, criterion: str) -> None:
    X, y = make_data(n, p, seed=23)
    model = fit_ridge(
        X, y, "auto", criterion=criterion, block_frames=6, lam_grid=GRID,  # type: ignore[arg-type]
        select_frames=20,
    )  # fmt: skip
    cv = model.cv
    assert cv is not None and cv.stride == 3
    assert model.lam == cv.lambdas[cv.best_index] and cv.scores[cv.best_index] == cv.scores.min()
    assert rel_err(model.weights_z, direct_weights(*standardize(X, y), model.lam)) < 1e-8


def test_short_calibrations_and_none_use_every_frame() -> None:
    X, y = make_data(39, 12, seed=24)
    short = fit_ridge(X, y, "auto", lam_grid=GRID, select_frames=20)
    X, y = make_data(61, 12, seed=24)
    every = fit_ridge(X, y, "auto", lam_grid=GRID, select_frames=None)
    assert short.cv is not None and every.cv is not None
    assert short.cv.stride == 1 and every.cv.stride == 1
    sub = fit_ridge(X, y, "auto", lam_grid=GRID, select_frames=20).cv
    assert sub is not None and sub.loo_mse_deg2 is not None and every.cv.loo_mse_deg2 is not None
    assert not np.allclose(sub.loo_mse_deg2, every.cv.loo_mse_deg2)  # really another curve


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_downdate_after_subsample_selection_equals_refit(n: int, p: int) -> None:
    X, y = make_data(n, p, seed=26)
    X = np.insert(X, 3, 2.0, axis=1)  # a constant column: zero rows in the factor
    model = fit_ridge(X, y, "auto", lam_grid=GRID, select_frames=20, keep_downdate=True)
    assert model.cv is not None and model.cv.stride == 3
    assert model.downdate_form == ("inverse_factor" if p <= n else "complement")
    keep = np.ones(p + 1, dtype=bool)
    keep[[0, 5, 7, p]] = False
    reduced = model.without_features(keep)
    ref = fit_ridge(X[:, keep], y, model.lam)
    assert rel_err(reduced.weights_z[keep], ref.weights_z) < 1e-8
    assert np.all(reduced.weights_z[~keep] == 0.0)


def test_inverse_factor_downdate_is_exact_at_small_lambda() -> None:
    """M_RR = B_R B_R^T, the primal factor's form, at a lambda far below the grid's."""
    X, y = make_realistic(200, 30, seed=27)
    model = fit_ridge(X, y, 1e-4, keep_downdate=True)
    assert model.downdate_form == "inverse_factor"
    keep = np.ones(30, dtype=bool)
    keep[[2, 11]] = False
    ref = fit_ridge(X[:, keep], y, 1e-4)
    assert rel_err(model.without_features(keep).weights_z[keep], ref.weights_z) < 1e-8


def test_arrays_keep_stride_and_form_and_read_older_ones() -> None:
    X, y = make_data(61, 12, seed=28)
    model = fit_ridge(X, y, "auto", lam_grid=GRID, select_frames=20, keep_downdate=True)
    arrays = model.to_arrays()
    # Not under the old name: a reader from before the inverse factor must not take it for a
    # complement basis (it finds no factor and keeps lost points frozen instead).
    assert "downdate_basis" not in arrays and "downdate_inverse_factor" in arrays
    back = RidgeModel.from_arrays(arrays)
    assert back.cv is not None and back.cv.stride == 3
    assert back.downdate_form == "inverse_factor"
    keep = np.arange(12) != 4
    assert np.array_equal(
        back.without_features(keep).weights_z, model.without_features(keep).weights_z
    )
    # Arrays as written before the inverse factor and the stride: a complement basis, stride 1.
    old = fit_ridge(X, y, "auto", lam_grid=GRID, keep_downdate=True)
    assert old.downdate_form == "complement"
    older = old.to_arrays()
    assert "downdate_basis" in older and "cv_stride" not in older
    read = RidgeModel.from_arrays(older)
    assert read.downdate_form == "complement" and read.cv is not None and read.cv.stride == 1
    assert np.allclose(
        read.without_features(keep).weights_z[keep],
        fit_ridge(X[:, keep], y, old.lam).weights_z,
        rtol=1e-8,
        atol=1e-10,
    )


@pytest.mark.parametrize("bad", [2, 0, True, 3.5, "all"])
def test_bad_select_frames_is_refused(bad: object) -> None:
    X, y = make_data(30, 5)
    with pytest.raises(RidgeInputError, match="select_frames"):
        fit_ridge(X, y, "auto", select_frames=bad)  # type: ignore[arg-type]


def test_block_too_long_for_the_subsample_is_a_clear_error() -> None:
    X, y = make_data(61, 12)
    with pytest.raises(RidgeInputError, match="too few frames"):
        fit_ridge(X, y, "auto", criterion="block", block_frames=60, select_frames=20)


def test_the_default_scores_every_frame_of_a_long_calibration() -> None:
    """The subsample route is an opt-in: measured unfaithful (docs/ridge.md)."""
    X, y = make_data(900, 4, seed=29)
    model = fit_ridge(X, y, "auto", lam_grid=GRID)
    assert model.cv is not None and model.cv.stride == 1
