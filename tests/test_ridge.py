"""Ridge: exactness against direct solves and brute-force refits, folding, serialisation, errors.

The references here are deliberately naive (np.linalg.solve on explicitly standardized data,
leave-out loops that refit) so that they share no code or trick with the module under test.
"""

from __future__ import annotations

import io

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.estimation.metrics import r2, rmse
from firmware_py.estimation.ridge import (
    DEFAULT_LAMBDA,
    RidgeInputError,
    RidgeModel,
    default_lambda_grid,
    fit_ridge,
)
from firmware_py.estimation.ridge_cv import BlockRoute, Spectrum, block_squares, check_blocks
from hal.errors import InputError

Arr = npt.NDArray[np.float64]
Index = npt.NDArray[np.intp]


def make_data(n: int, p: int, seed: int = 0) -> tuple[Arr, Arr]:
    """Pixel-like coordinates (offset, scaled) and an angle linear in them plus noise."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(50.0, 400.0, p) + rng.standard_normal((n, p)) * rng.uniform(0.5, 5.0, p)
    y = (X - X.mean(0)) @ rng.standard_normal(p) + 3.0 * rng.standard_normal(n) + 5.0
    return X, y


def make_realistic(n: int, p: int, seed: int = 0) -> tuple[Arr, Arr]:
    """A few smooth latent signals mixed into many columns, plus small noise (low rank)."""
    rng = np.random.default_rng(seed)
    t_s = np.arange(n) / 63.0
    angle = 40.0 * np.sin(2 * np.pi * t_s / 4.0)
    latents = np.stack([angle / 40.0, np.cos(2 * np.pi * t_s / 4.0), np.sin(0.3 * t_s)], axis=1)
    X = rng.uniform(50, 400, p) + latents @ rng.standard_normal((3, p)) * 3.0
    X += 0.05 * rng.standard_normal((n, p))
    return X, angle + 0.5 * rng.standard_normal(n)


def standardize(X: Arr, y: Arr) -> tuple[Arr, Arr]:
    return (X - X.mean(0)) / X.std(0), (y - y.mean()) / y.std()


def direct_weights(Z: Arr, t: Arr, lam: float) -> Arr:
    return np.asarray(np.linalg.solve(Z.T @ Z + lam * np.eye(Z.shape[1]), Z.T @ t), np.float64)


def heldout_mse(Z: Arr, t: Arr, lam: float, groups: list[tuple[Index, Index]]) -> float:
    """Refit without each left-out set (re-centering on what remains), score its scored part.

    The column scales stay those of the full data, as in the module's CV.
    """
    n = int(Z.shape[0])
    sq = 0.0
    for left_out, scored in groups:
        train = np.setdiff1d(np.arange(n), left_out)
        mu, tm = Z[train].mean(0), float(t[train].mean())
        w = direct_weights(Z[train] - mu, t[train] - tm, lam)
        e = t[scored] - tm - (Z[scored] - mu) @ w
        sq += float(e @ e)
    return sq / n


def rel_err(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


SHAPES = [pytest.param(40, 12, id="primal"), pytest.param(12, 40, id="kernel")]


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_fixed_lambda_matches_direct_solve(n: int, p: int) -> None:
    X, y = make_data(n, p)
    model = fit_ridge(X, y)
    assert model.lam == DEFAULT_LAMBDA == 10.0
    assert model.solver == ("primal" if p <= n else "kernel")
    assert rel_err(model.weights_z, direct_weights(*standardize(X, y), 10.0)) < 1e-8


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_downdate_factor_path_matches_direct_solve(n: int, p: int) -> None:
    """keep_downdate also keeps the Cholesky's factor; it must give the same weights."""
    X, y = make_data(n, p, seed=3)
    model = fit_ridge(X, y, 2.5, keep_downdate=True)
    assert model.downdate_form == ("inverse_factor" if p <= n else "complement")
    assert rel_err(model.weights_z, direct_weights(*standardize(X, y), 2.5)) < 1e-8


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(3, 30),
    p=st.integers(1, 30),
    lam=st.floats(1e-2, 1e4),
    seed=st.integers(0, 2**16),
)
def test_primal_and_kernel_give_the_same_weights(n: int, p: int, lam: float, seed: int) -> None:
    X, y = make_data(n, p, seed)
    wp = fit_ridge(X, y, lam, solver="primal").weights_z
    wk = fit_ridge(X, y, lam, solver="kernel").weights_z
    assert np.allclose(wp, wk, rtol=1e-8, atol=1e-10 * np.max(np.abs(wp)))
    auto_p = fit_ridge(X, y, "auto", solver="primal").cv
    auto_k = fit_ridge(X, y, "auto", solver="kernel").cv
    assert auto_p is not None and auto_k is not None
    assert auto_p.loo_mse_deg2 is not None and auto_k.loo_mse_deg2 is not None
    assert np.allclose(auto_p.loo_mse_deg2, auto_k.loo_mse_deg2, rtol=1e-7)
    gcv_p = fit_ridge(X, y, "auto", solver="primal", criterion="gcv").cv
    gcv_k = fit_ridge(X, y, "auto", solver="kernel", criterion="gcv").cv
    assert gcv_p is not None and gcv_k is not None
    assert np.allclose(gcv_p.gcv_mse_deg2, gcv_k.gcv_mse_deg2, rtol=1e-7)
    assert np.allclose(gcv_p.gcv_mse_deg2, auto_p.gcv_mse_deg2, rtol=1e-7)


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_loo_curve_matches_brute_force_refits(n: int, p: int) -> None:
    X, y = make_data(n, p, seed=1)
    model = fit_ridge(X, y, "auto", lam_grid=default_lambda_grid(1e-2, 1e5, 12))
    assert model.cv is not None
    Z, t = standardize(X, y)
    frames = [(np.array([i]), np.array([i])) for i in range(n)]
    brute = [heldout_mse(Z, t, lam, frames) * y.var() for lam in model.cv.lambdas]
    assert model.cv.loo_mse_deg2 is not None
    assert np.max(np.abs(model.cv.loo_mse_deg2 / brute - 1.0)) < 1e-8


def test_loo_on_low_rank_features_matches_brute_force() -> None:
    X, y = make_realistic(50, 20)
    model = fit_ridge(X, y, "auto", lam_grid=[0.1, 10.0, 1000.0])
    assert model.cv is not None
    Z, t = standardize(X, y)
    frames = [(np.array([i]), np.array([i])) for i in range(50)]
    brute = [heldout_mse(Z, t, lam, frames) * y.var() for lam in model.cv.lambdas]
    assert model.cv.loo_mse_deg2 is not None
    assert np.max(np.abs(model.cv.loo_mse_deg2 / brute - 1.0)) < 1e-8


@pytest.mark.parametrize(("n", "p"), [*SHAPES, pytest.param(30, 1, id="one-feature")])
@pytest.mark.parametrize("route", ["eigen", "tridiagonal"])
def test_gcv_matches_explicit_hat_matrix(n: int, p: int, route: str) -> None:
    """criterion="gcv" alone takes the tridiagonal route; keep_downdate forces the eigen one."""
    X, y = make_data(n, p, seed=2)
    model = fit_ridge(
        X, y, "auto", criterion="gcv", lam_grid=[0.05, 3.0, 200.0],
        keep_downdate=route == "eigen",
    )  # fmt: skip
    assert model.cv is not None
    assert (model.cv.loo_mse_deg2 is None) == (route == "tridiagonal")
    assert model.lam == model.cv.lambdas[np.argmin(model.cv.gcv_mse_deg2)]
    Zs, ts = standardize(X, y)
    assert rel_err(model.weights_z, direct_weights(Zs, ts, model.lam)) < 1e-8
    Z, t = standardize(X, y)
    for lam, gcv in zip(model.cv.lambdas, model.cv.gcv_mse_deg2, strict=True):
        H = np.full((n, n), 1.0 / n) + Z @ np.linalg.solve(Z.T @ Z + lam * np.eye(p), Z.T)
        r = t - H @ t
        ref = np.mean(r**2) / (1.0 - np.trace(H) / n) ** 2 * y.var()
        assert abs(gcv / ref - 1.0) < 1e-8


@pytest.mark.parametrize(("n", "p"), SHAPES)
@pytest.mark.parametrize(("block", "gap"), [(1, 0), (5, 0), (4, 2)])
def test_block_cv_matches_brute_force_refits(n: int, p: int, block: int, gap: int) -> None:
    X, y = make_data(n, p, seed=4)
    model = fit_ridge(
        X, y, "auto", criterion="block", block_frames=block, gap_frames=gap,
        lam_grid=[0.05, 1.0, 30.0, 1e4],
    )  # fmt: skip
    assert model.cv is not None and model.cv.block_mse_deg2 is not None
    assert model.cv.loo_mse_deg2 is not None
    Z, t = standardize(X, y)
    groups = [
        (np.arange(max(0, s - gap), min(n, s + block + gap)), np.arange(s, min(n, s + block)))
        for s in range(0, n, block)
    ]
    brute = [heldout_mse(Z, t, lam, groups) * y.var() for lam in model.cv.lambdas]
    assert np.max(np.abs(model.cv.block_mse_deg2 / brute - 1.0)) < 1e-8
    if block == 1 and gap == 0:
        assert np.allclose(model.cv.block_mse_deg2, model.cv.loo_mse_deg2, rtol=1e-10)


@pytest.mark.parametrize(
    ("n", "p", "block", "gap"),
    [(40, 12, 5, 0), (40, 12, 4, 2), (47, 12, 5, 3), (60, 12, 4, 9), (400, 20, 100, 50)],
)
@pytest.mark.parametrize("route", ["woodbury", "refit", "auto"])
def test_both_block_cv_routes_match_brute_force_refits(
    n: int, p: int, block: int, gap: int, route: BlockRoute
) -> None:
    """The m x m held-out systems and the per-fold eigendecompositions compute one quantity;
    at 400 x 20 with 200-frame spans "auto" takes the refit. Gaps that are not a multiple of
    the block, longer than it, and a last block cut short check the systems' shared tiles."""
    X, y = make_data(n, p, seed=4)
    Z, t = standardize(X, y)
    spec = Spectrum.of(Z, t, kernel=False)
    lams = np.array([0.05, 1.0, 30.0, 1e4])
    phi = spec.phi(lams)
    resid = t[:, None] - spec.rows @ (spec.proj[:, None] * phi)
    blocks = check_blocks(n, block, gap)
    groups = [
        (
            np.arange(span.start, span.stop),
            np.arange(span.start + part.start, span.start + part.stop),
        )
        for span, part in blocks
    ]
    brute = np.array([heldout_mse(Z, t, lam, groups) * n for lam in lams])
    got = block_squares(spec, t, resid, phi, lams, blocks, route)
    assert np.max(np.abs(got / brute - 1.0)) < 1e-8


def test_the_refit_route_is_for_primal_fits() -> None:
    X, y = make_data(12, 40, seed=4)
    Z, t = standardize(X, y)
    spec = Spectrum.of(Z, t, kernel=True)
    lams = np.array([1.0])
    phi = spec.phi(lams)
    resid = t[:, None] - spec.rows @ (spec.proj[:, None] * phi)
    with pytest.raises(RidgeInputError, match="primal"):
        block_squares(spec, t, resid, phi, lams, check_blocks(12, 3, 0), "refit")


@pytest.mark.parametrize("criterion", ["loo", "gcv", "block"])
def test_auto_picks_the_minimum_and_refits_there(criterion: str) -> None:
    X, y = make_realistic(120, 30, seed=5)
    model = fit_ridge(X, y, "auto", criterion=criterion)  # type: ignore[arg-type]
    cv = model.cv
    assert cv is not None and cv.criterion == criterion
    assert cv.lambdas.shape == cv.gcv_mse_deg2.shape == cv.scores.shape == (25,)
    assert np.allclose(cv.lambdas, default_lambda_grid())
    assert model.lam == cv.lambdas[cv.best_index]
    assert cv.scores[cv.best_index] == np.min(cv.scores)
    fixed = fit_ridge(X, y, model.lam)
    assert rel_err(model.weights_z, fixed.weights_z) < 1e-8


def test_block_cv_is_less_optimistic_than_loo_on_smooth_series() -> None:
    """Neighbouring frames are near duplicates: LOO should look better than held-out blocks."""
    X, y = make_realistic(400, 60, seed=6)
    # Low-pass filtered noise, as after the paper's Butterworth: errors correlated over ~0.5 s.
    rng = np.random.default_rng(6)
    window = np.ones(31) / 31
    X += np.apply_along_axis(np.convolve, 0, rng.standard_normal(X.shape), window, "same")
    y += 3.0 * np.convolve(rng.standard_normal(y.size), window, "same")
    cv = fit_ridge(X, y, "auto", criterion="block", block_frames=63).cv
    assert cv is not None and cv.block_mse_deg2 is not None and cv.loo_mse_deg2 is not None
    assert np.min(cv.block_mse_deg2) > 1.5 * np.min(cv.loo_mse_deg2)


@pytest.mark.parametrize(("n", "p"), [*SHAPES, pytest.param(25, 1, id="one-feature")])
def test_raw_weights_equal_unstandardized_z_prediction(n: int, p: int) -> None:
    X, y = make_data(n, p, seed=7)
    model = fit_ridge(X, y, 4.0)
    Xnew = make_data(9, p, seed=8)[0]
    z_pred = (Xnew - X.mean(0)) / X.std(0) @ model.weights_z * y.std() + y.mean()
    assert np.allclose(model.predict(Xnew), z_pred, rtol=1e-10, atol=1e-9)
    assert np.allclose(Xnew @ model.weights_raw + model.intercept_deg, z_pred, atol=1e-9)
    one = model.predict(Xnew[3])
    assert one.shape == () and float(one) == pytest.approx(z_pred[3], abs=1e-9)


def test_one_feature_closed_form() -> None:
    X, y = make_data(30, 1, seed=9)
    Z, t = standardize(X, y)
    model = fit_ridge(X, y, 10.0)
    assert model.weights_z[0] == pytest.approx(float(Z[:, 0] @ t) / (float(Z[:, 0] @ Z[:, 0]) + 10))


@pytest.mark.parametrize(("n", "p"), SHAPES)
@pytest.mark.parametrize("value", [0.0, 0.1, 317.3])
def test_constant_column_gets_weight_zero(n: int, p: int, value: float) -> None:
    X, y = make_data(n, p, seed=10)
    Xc = np.insert(X, 2, value, axis=1)
    for lam in (10.0, "auto"):
        model = fit_ridge(Xc, y, lam)
        assert model.constant[2] and model.constant.sum() == 1
        assert model.weights_z[2] == 0.0 and model.weights_raw[2] == 0.0
        assert np.all(np.isfinite(model.weights_raw))
        ref = fit_ridge(X, y, model.lam)
        assert rel_err(np.delete(model.weights_z, 2), ref.weights_z) < 1e-8
        assert np.allclose(model.predict(Xc), ref.predict(X), atol=1e-8)


def test_input_is_not_modified() -> None:
    X, y = make_data(20, 8)
    X0, y0 = X.copy(), y.copy()
    fit_ridge(X, y, "auto", keep_downdate=True)
    assert np.array_equal(X, X0) and np.array_equal(y, y0)


@pytest.mark.parametrize(("n", "p"), SHAPES)
@pytest.mark.parametrize("lam", [10.0, "auto"])
def test_without_features_equals_refit_on_kept_columns(n: int, p: int, lam: object) -> None:
    X, y = make_data(n, p, seed=11)
    X = np.insert(X, 0, 7.0, axis=1)  # a constant column rides along
    model = fit_ridge(X, y, lam, keep_downdate=True)  # type: ignore[arg-type]
    rng = np.random.default_rng(0)
    for n_removed in (1, 3, p // 2, p):
        keep = np.ones(p + 1, dtype=bool)
        keep[rng.choice(np.arange(1, p + 1), n_removed, replace=False)] = False
        reduced = model.without_features(keep)
        assert np.all(reduced.weights_z[~keep] == 0.0) and np.array_equal(reduced.kept, keep)
        if keep[1:].any():
            ref = fit_ridge(X[:, keep], y, model.lam)
            assert rel_err(reduced.weights_z[keep], ref.weights_z) < 1e-8
            assert np.allclose(reduced.predict(X), ref.predict(X[:, keep]), rtol=1e-9, atol=1e-8)
        else:
            assert np.allclose(reduced.predict(X), y.mean())
    # Absolute masks: keeping everything again restores the full model.
    restored = model.without_features(keep).without_features(np.ones(p + 1, dtype=bool))
    assert np.allclose(restored.weights_z, model.weights_z, rtol=1e-12, atol=0)


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_common_scale_penalises_every_raw_weight_alike(n: int, p: int) -> None:
    """One pooled scale s for every feature: the raw weights solve
    (Xc^T Xc + lam s^2 I) w = Xc^T yc, s^2 the mean of the features' variances; and the
    downdate keeps that scale (the model refit without the lost features, same s)."""
    X, y = make_data(n, p, seed=5)
    lam = 2.5
    model = fit_ridge(X, y, lam, common_scale=True, keep_downdate=True)
    Xc, yc = X - X.mean(0), y - y.mean()
    s2 = float(np.mean(X.var(0)))
    direct = np.linalg.solve(Xc.T @ Xc + lam * s2 * np.eye(p), Xc.T @ yc)
    assert rel_err(model.weights_raw, direct) < 1e-8
    keep = np.ones(p, dtype=bool)
    keep[[0, 3, 7]] = False
    Xk = Xc[:, keep]
    refit = np.linalg.solve(Xk.T @ Xk + lam * s2 * np.eye(int(keep.sum())), Xk.T @ yc)
    assert rel_err(model.without_features(keep).weights_raw[keep], refit) < 1e-8
    # Each feature on its own scale (the default) is a different fit.
    assert rel_err(fit_ridge(X, y, lam).weights_raw, direct) > 1e-3


def test_without_features_needs_the_downdate_factor() -> None:
    X, y = make_data(20, 5)
    with pytest.raises(RidgeInputError, match="keep_downdate"):
        fit_ridge(X, y).without_features(np.ones(5, dtype=bool))
    with pytest.raises(RidgeInputError, match="shape"):
        fit_ridge(X, y, keep_downdate=True).without_features(np.ones(4, dtype=bool))


@pytest.mark.parametrize("include_downdate", [True, False])
def test_arrays_round_trip_through_npz_without_pickle(include_downdate: bool) -> None:
    X, y = make_data(30, 10, seed=12)
    model = fit_ridge(X, y, "auto", criterion="block", block_frames=5, keep_downdate=True)
    arrays = model.to_arrays(include_downdate=include_downdate)
    assert all(isinstance(v, np.ndarray) for v in arrays.values())
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as npz:
        back = RidgeModel.from_arrays(npz)
    assert back.lam == model.lam and back.solver == model.solver
    assert np.array_equal(back.weights_raw, model.weights_raw)
    assert back.intercept_deg == model.intercept_deg
    assert np.array_equal(back.predict(X), model.predict(X))
    assert back.cv is not None and model.cv is not None
    assert np.array_equal(back.cv.block_mse_deg2, model.cv.block_mse_deg2)  # type: ignore[arg-type]
    assert back.cv.criterion == "block"
    assert (back.downdate_basis is not None) == include_downdate
    if include_downdate:
        keep = np.arange(10) != 4
        assert np.array_equal(
            back.without_features(keep).weights_z, model.without_features(keep).weights_z
        )


def test_arrays_round_trip_without_a_loo_curve() -> None:
    X, y = make_data(30, 10, seed=12)
    model = fit_ridge(X, y, "auto", criterion="gcv")
    back = RidgeModel.from_arrays(model.to_arrays())
    assert back.cv is not None and back.cv.loo_mse_deg2 is None
    assert back.cv.best_index == model.cv.best_index  # type: ignore[union-attr]
    assert np.array_equal(back.predict(X), model.predict(X))


def test_damaged_arrays_are_rejected() -> None:
    X, y = make_data(30, 10)
    arrays = fit_ridge(X, y).to_arrays()
    bad = dict(arrays, weights_raw=arrays["weights_raw"] * 1.01)
    with pytest.raises(RidgeInputError, match="inconsistent"):
        RidgeModel.from_arrays(bad)
    missing = {k: v for k, v in arrays.items() if k != "feature_std"}
    with pytest.raises(RidgeInputError, match="feature_std"):
        RidgeModel.from_arrays(missing)


def test_model_arrays_are_read_only() -> None:
    X, y = make_data(20, 5)
    model = fit_ridge(X, y)
    with pytest.raises(ValueError, match="read-only"):
        model.weights_raw[0] = 1.0


@pytest.mark.parametrize("where", ["X", "y"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_is_a_clear_value_error(where: str, bad: float) -> None:
    X, y = make_data(20, 5)
    if where == "X":
        X[4, 2] = bad
    else:
        y[6] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        fit_ridge(X, y)
    model = fit_ridge(*make_data(20, 5))
    with pytest.raises(ValueError, match="NaN"):
        model.predict(np.full(5, np.nan))


@pytest.mark.parametrize(
    ("X", "y", "kwargs", "match"),
    [
        (np.ones((5, 3)), np.arange(5.0), {}, "no feature varies"),
        (np.random.default_rng(0).normal(size=(5, 3)), np.full(5, 2.0), {}, "angle does not vary"),
        (np.ones(5), np.arange(5.0), {}, "features must be"),
        (np.ones((5, 3)), np.arange(4.0), {}, "angle must have shape"),
        (np.eye(5), np.arange(5.0), {"lam": 0.0}, "positive"),
        (np.eye(5), np.arange(5.0), {"lam": "best"}, "positive"),
        (np.eye(5), np.arange(5.0), {"lam": "auto", "lam_grid": [-1.0]}, "lam_grid"),
        (np.eye(5), np.arange(5.0), {"solver": "dual"}, "solver"),
        (np.eye(5), np.arange(5.0), {"lam": "auto", "criterion": "block"}, "too few frames"),
    ],
)
def test_bad_input_raises(X: Arr, y: Arr, kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(RidgeInputError, match=match):
        fit_ridge(X, y, **kwargs)  # type: ignore[arg-type]


def test_predict_rejects_wrong_width() -> None:
    model = fit_ridge(*make_data(20, 5))
    with pytest.raises(RidgeInputError, match="features"):
        model.predict(np.ones((3, 4)))


def test_metrics_on_raw_angles() -> None:
    t = np.array([0.0, 10.0, 20.0, 30.0])
    assert rmse(t, t + 2.0) == pytest.approx(2.0)
    assert r2(t, t) == 1.0
    assert r2(t, np.full(4, 15.0)) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="length"):
        rmse(t, t[:3])
    with pytest.raises(ValueError, match="NaN"):
        r2(t, np.array([0.0, np.nan, 1.0, 2.0]))
    with pytest.raises(ValueError, match="does not vary"):
        r2(np.ones(4), t)


def test_fit_is_accurate_on_low_rank_features() -> None:
    """End to end on the realistic generator: calibrate on the first part, score the rest."""
    X, y = make_realistic(600, 200, seed=13)
    model = fit_ridge(X[:450], y[:450], "auto", criterion="block")
    pred = model.predict(X[450:])
    assert rmse(y[450:], pred) < 2.0
    assert r2(y[450:], pred) > 0.98


def test_common_scale_keeps_a_barely_moving_feature_from_amplifying_its_drift() -> None:
    """Why the long-session settings use one scale: a point that barely moves during
    calibration but follows the angle gets, on its own z-scale, a raw weight of degrees per
    hundredth of a pixel, so tracking drift on it (a pixel, say) reads as a large angle."""
    rng = np.random.default_rng(2)
    n = 600
    angle = 30.0 * np.sin(2 * np.pi * np.arange(n) / 250.0)
    moving = angle[:, None] / 10 + rng.standard_normal((n, 20))  # px, noisy trackers
    still = angle[:, None] / 3000 + 0.001 * rng.standard_normal((n, 1))  # 0.01 px of motion
    X = np.hstack([moving, still]) + 100.0
    drift = np.zeros(21)
    drift[-1] = 1.0  # one pixel of drift on the still point
    jump = {
        common: abs(float(fit_ridge(X, angle, 10.0, common_scale=common).weights_raw @ drift))
        for common in (False, True)
    }
    assert jump[False] > 100.0  # hundreds of degrees from its own scale
    assert jump[True] < 0.1 * jump[False]


def test_a_lambda_too_small_for_a_singular_gram_matrix_is_an_input_error() -> None:
    """More features than rounding can separate from zero: Cholesky fails, one line says why."""
    X = np.tile(np.arange(30.0)[:, None], (1, 8))  # eight equal columns: a rank-1 Gram matrix
    y = np.arange(30.0)
    assert fit_ridge(X, y, 1e-6).lam == 1e-6
    with pytest.raises(RidgeInputError, match="not positive definite at lambda 1e-300"):
        fit_ridge(X, y, 1e-300)


def test_r2_on_one_frame_says_there_are_too_few_not_that_the_angle_is_flat() -> None:
    with pytest.raises(InputError, match="R\\^2 needs at least 2 frames, got 1"):
        r2([10.0], [9.0])
    with pytest.raises(InputError, match="does not vary"):
        r2([10.0, 10.0], [9.0, 11.0])
