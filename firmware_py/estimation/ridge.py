"""Ridge regression from a feature vector (tracked-point coordinates) to the wrist angle.

The paper z-scores every feature and the angle with the calibration statistics and solves ridge
in closed form with lambda = 10, no intercept (centering removes it). This module does the same
and adds what a device needs:

- The cheaper of the two equal systems: primal (features x features, Z^T Z + lam I) when there
  are no more features than frames, kernel (frames x frames, Z Z^T + lam I) otherwise. A short
  calibration clip (400 frames, 2000 features) then solves 400 x 400, not 2000 x 2000.
- ``lam="auto"``: lambda from a log grid by cross-validation computed from one factorization,
  no refit per lambda (ridge_cv.py): an eigendecomposition of the smaller Gram matrix (or, for
  GCV alone, one tridiagonal reduction). ``select_frames=N`` instead scores the grid on every
  k-th frame of a long calibration (between N and 2N frames, each lambda at its equivalent on
  the subsample) and then makes ONE Cholesky fit on all frames: far cheaper on a long
  calibration, but measured NOT faithful (on simulated calibrations it chose 3.8-110x larger
  lambdas than all frames do with LOO, and its models' test RMSE was worse on average, 3.74
  -> 5.12 deg), so it is not the default (docs/ridge.md).
- The standardization folded into raw-unit weights and an intercept, so that run time is one dot
  product, and a model that is plain arrays (the model file is data, never pickle).
- An exact downdate for lost points: the model refit without some features, from a stored factor
  of (Z^T Z + lam I)^-1, without the calibration data. The factor comes from the fit's own
  Cholesky (primal: the inverse factor C^-T; kernel: Z^T L^-T), or from the eigendecomposition
  when one was made anyway.

Cross-validation holds the column scales fixed at the calibration statistics; the mean (the
intercept) is refit exactly, because the hat matrix includes its 1/n term. That is the quantity
the brute-force tests refit.

Frame-wise leave-one-out is optimistic on a time series: at 63 Hz a frame's neighbours are near
duplicates of it, so "held out" frames are predicted almost from themselves and the curve favours
too little regularization. ``criterion="block"`` leaves out contiguous blocks (optionally with a
gap on each side, "h-block" CV) instead, exactly, from the same factorization; it costs about
``2 n (block + 2 gap) r`` flops per grid value on top (ridge_cv.block_squares).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal, TypeAlias, cast

import numpy as np
import numpy.typing as npt
import scipy.linalg as sla
from scipy.linalg import lapack

from .ridge_cv import (
    Criterion,
    CVCurve,
    RidgeInputError,
    Spectrum,
    cv_curve,
    default_lambda_grid,
    gcv_tridiagonal,
    lambda_grid,
    select_on_subsample,
    selection_stride,
)

__all__ = [
    "DEFAULT_LAMBDA",
    "CVCurve",
    "Criterion",
    "DowndateForm",
    "RidgeInputError",
    "RidgeModel",
    "Solver",
    "default_lambda_grid",
    "fit_ridge",
]

Float64Array: TypeAlias = npt.NDArray[np.float64]
BoolArray: TypeAlias = npt.NDArray[np.bool_]
Solver: TypeAlias = Literal["auto", "primal", "kernel"]
DowndateForm: TypeAlias = Literal["complement", "inverse_factor"]

DEFAULT_LAMBDA = 10.0
"""The paper's lambda, on z-scored features and angle."""

# The array name of each downdate form in ``to_arrays`` (older model files hold the first only).
_DOWNDATE_KEYS: dict[DowndateForm, str] = {
    "complement": "downdate_basis",
    "inverse_factor": "downdate_inverse_factor",
}
# Each stored array's kinds (numpy dtype.kind: real numbers, bool, text) and dimensions, so that
# a damaged or hand-made file is refused by name instead of cast (a string array cast to bool
# reads as all True) or failing later, when a point is lost and the downdate first runs.
_REAL = "fiu"
_ARRAY_LAYOUT: dict[str, tuple[str, int]] = {
    "lam": (_REAL, 0), "feature_mean": (_REAL, 1), "feature_std": (_REAL, 1),
    "angle_mean_deg": (_REAL, 0), "angle_std_deg": (_REAL, 0), "weights_z": (_REAL, 1),
    "weights_raw": (_REAL, 1), "intercept_deg": (_REAL, 0), "constant": ("b", 1),
    "kept": ("b", 1), "solver": ("U", 0), "cv_lambdas": (_REAL, 1),
    "cv_gcv_mse_deg2": (_REAL, 1), "cv_criterion": ("U", 0), "cv_loo_mse_deg2": (_REAL, 1),
    "cv_block_mse_deg2": (_REAL, 1), "cv_stride": ("iu", 0), "downdate_basis": (_REAL, 2),
    "downdate_inverse_factor": (_REAL, 2), "downdate_weights_z": (_REAL, 1),
}  # fmt: skip
# A column whose standard deviation is below this fraction of its mean is constant: its
# z-score would be rounding noise blown up to unit variance, so it gets weight 0 instead.
_CONSTANT_RTOL = 1e-12


def _readonly(a: npt.ArrayLike, dtype: type[np.generic]) -> npt.NDArray[np.generic]:
    """A read-only view: a frozen model must not change through its arrays."""
    view = np.asarray(a, dtype=dtype).view()
    view.setflags(write=False)
    return view


@dataclass(frozen=True, eq=False)
class RidgeModel:
    """A fitted estimator: angle_deg = X_raw @ weights_raw + intercept_deg.

    ``weights_z`` are the ridge weights on z-scored features predicting the z-scored angle; the
    raw-unit weights and the intercept are derived from them in ``__post_init__`` so the two can
    never disagree. Constant features have std stored as 1 and weight 0. ``kept`` is False for
    features removed by ``without_features``. ``downdate_basis`` (B, features x r) and
    ``downdate_weights_z`` (the full fit's z-space weights) are only present when the model was
    fitted with ``keep_downdate=True``. ``downdate_form`` says how B gives
    M = (Z^T Z + lam I)^-1: ``"complement"``, M = (I - B B^T) / lam (from an eigendecomposition,
    or the kernel Cholesky: r = frames); ``"inverse_factor"``, M = B B^T with B = C^-T the
    inverse of the primal Cholesky factor (r = features; M_RR is then formed without a
    subtraction). ``to_arrays`` stores them as ``downdate_basis`` (complement, the only form
    of older model files) and ``downdate_inverse_factor``.
    """

    lam: float
    feature_mean: Float64Array
    feature_std: Float64Array
    angle_mean_deg: float
    angle_std_deg: float
    weights_z: Float64Array
    constant: BoolArray
    kept: BoolArray
    solver: Literal["primal", "kernel"]
    cv: CVCurve | None = None
    downdate_basis: Float64Array | None = field(default=None, repr=False)
    downdate_weights_z: Float64Array | None = field(default=None, repr=False)
    downdate_form: DowndateForm = "complement"
    # Derived in __post_init__ from the fields above, never passed in.
    weights_raw: Float64Array = field(init=False, repr=False)
    intercept_deg: float = field(init=False)

    def __post_init__(self) -> None:
        p = np.shape(self.weights_z)
        if len(p) != 1:
            raise RidgeInputError(f"weights must be 1-D, got shape {p}")
        for name, dtype in (
            ("feature_mean", np.float64),
            ("feature_std", np.float64),
            ("weights_z", np.float64),
            ("constant", np.bool_),
            ("kept", np.bool_),
        ):
            arr = _readonly(getattr(self, name), dtype)
            if arr.shape != p:
                raise RidgeInputError(f"{name} has shape {arr.shape}, weights have {p}")
            object.__setattr__(self, name, arr)
        if self.downdate_basis is not None:
            basis = _readonly(self.downdate_basis, np.float64)
            full = self.downdate_weights_z
            if basis.ndim != 2 or basis.shape[0] != p[0] or full is None or np.shape(full) != p:
                raise RidgeInputError("downdate needs a features x r basis and the full weights")
            if self.downdate_form not in ("complement", "inverse_factor"):
                raise RidgeInputError(f"unknown downdate form {self.downdate_form!r}")
            object.__setattr__(self, "downdate_basis", basis)
            object.__setattr__(self, "downdate_weights_z", _readonly(full, np.float64))
        if not (self.lam > 0 and np.all(self.feature_std > 0) and self.angle_std_deg > 0):
            raise RidgeInputError("lambda and all standard deviations must be positive")
        w_raw = self.angle_std_deg * self.weights_z / self.feature_std
        object.__setattr__(self, "weights_raw", _readonly(w_raw, np.float64))
        object.__setattr__(
            self, "intercept_deg", float(self.angle_mean_deg - w_raw @ self.feature_mean)
        )

    @property
    def n_features(self) -> int:
        return int(self.weights_z.shape[0])

    def predict(self, X: npt.ArrayLike) -> Float64Array:
        """Angle in degrees for each row of X (frames x features), or for one feature vector.

        One dot product with the folded weights. A single row (n_features,) gives a 0-d array
        (use ``float()``). NaN features are rejected: a lost point must be removed with
        ``without_features``, not fed in.
        """
        Xa = np.asarray(X, dtype=np.float64)
        if Xa.ndim not in (1, 2) or Xa.shape[-1] != self.n_features:
            raise RidgeInputError(
                f"expected (frames, {self.n_features}) or ({self.n_features},) features, "
                f"got shape {Xa.shape}"
            )
        if not np.all(np.isfinite(Xa)):
            raise RidgeInputError("features contain NaN or infinity; remove lost points first")
        return np.asarray(Xa @ self.weights_raw + self.intercept_deg)

    def without_features(self, keep_mask: npt.ArrayLike) -> RidgeModel:
        """The model refit on the kept features only, by an exact downdate (no data needed).

        ``keep_mask`` (n_features,) is absolute, relative to the calibration features, not
        combined with earlier removals: a point that recovers can be put back. Removed features
        get weight 0, so the feature layout (and the run-time dot product) stays the same.

        With M = (Z^T Z + lam I)^-1 and R the removed set, the refit weights on the kept set K
        are w_K - M_KR M_RR^-1 w_R (block inverse), costing O(|R| r (|R| + p)). With
        M = (I - B B^T)/lam that is w_K + B_K B_R^T (I - B_R B_R^T)^-1 w_R, where
        I - B_R B_R^T = lam M_RR is formed by a subtraction (a few digits lost for lambda << 1);
        with M = B B^T it is w_K - B_K B_R^T (B_R B_R^T)^-1 w_R. M_RR's conditioning is about
        (largest eigenvalue + lam) / lam either way.
        """
        keep = np.asarray(keep_mask, dtype=np.bool_)
        if keep.shape != (self.n_features,):
            raise RidgeInputError(f"keep_mask must have shape ({self.n_features},)")
        if self.downdate_basis is None or self.downdate_weights_z is None:
            raise RidgeInputError("this model has no downdate factor: fit with keep_downdate=True")
        basis, w_full = self.downdate_basis, self.downdate_weights_z
        removed = np.flatnonzero(~keep & ~self.constant)  # constant rows of B are zero anyway
        if removed.size == 0:
            w = w_full.copy()
        else:
            b_r = basis[removed]
            complement = self.downdate_form == "complement"
            m_rr = np.eye(removed.size) - b_r @ b_r.T if complement else b_r @ b_r.T
            t = sla.cho_solve(sla.cho_factor(m_rr, check_finite=False), w_full[removed])
            w = w_full + basis @ (b_r.T @ t) if complement else w_full - basis @ (b_r.T @ t)
        w[~keep] = 0.0
        return replace(self, weights_z=w, kept=keep)

    def to_arrays(self, *, include_downdate: bool = True) -> dict[str, np.ndarray]:
        """The model as named numpy arrays (0-d for scalars), loadable without pickle.

        The downdate factor is features x r (up to 32 MB at 2000 features); leave it out with
        ``include_downdate=False`` when the device will not need to drop lost points.
        """
        out: dict[str, np.ndarray] = {
            "lam": np.asarray(self.lam),
            "feature_mean": np.array(self.feature_mean),
            "feature_std": np.array(self.feature_std),
            "angle_mean_deg": np.asarray(self.angle_mean_deg),
            "angle_std_deg": np.asarray(self.angle_std_deg),
            "weights_z": np.array(self.weights_z),
            "weights_raw": np.array(self.weights_raw),
            "intercept_deg": np.asarray(self.intercept_deg),
            "constant": np.array(self.constant),
            "kept": np.array(self.kept),
            "solver": np.asarray(self.solver),
        }
        if self.cv is not None:
            out["cv_lambdas"] = np.array(self.cv.lambdas)
            out["cv_gcv_mse_deg2"] = np.array(self.cv.gcv_mse_deg2)
            out["cv_criterion"] = np.asarray(self.cv.criterion)
            if self.cv.loo_mse_deg2 is not None:
                out["cv_loo_mse_deg2"] = np.array(self.cv.loo_mse_deg2)
            if self.cv.block_mse_deg2 is not None:
                out["cv_block_mse_deg2"] = np.array(self.cv.block_mse_deg2)
            if self.cv.stride != 1:  # arrays without it (older files) read back as stride 1
                out["cv_stride"] = np.asarray(self.cv.stride)
        if include_downdate and self.downdate_basis is not None:
            assert self.downdate_weights_z is not None
            # Each form under its own name: a reader that predates the inverse factor finds no
            # "downdate_basis" and keeps the lost points frozen, instead of misreading C^-T as
            # a complement basis (which would give wrong weights).
            out[_DOWNDATE_KEYS[self.downdate_form]] = np.array(self.downdate_basis)
            out["downdate_weights_z"] = np.array(self.downdate_weights_z)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> RidgeModel:
        """Rebuild a model from ``to_arrays`` output (or an ``np.load`` of it).

        The stored raw weights and intercept are checked against the ones derived from the
        z-space weights, so a damaged or hand-edited file fails here rather than at run time.
        """
        for name, (kinds, ndim) in _ARRAY_LAYOUT.items():
            if name not in arrays:
                continue
            array = np.asarray(arrays[name])
            if array.dtype.kind not in kinds or array.ndim != ndim:
                raise RidgeInputError(f"model array {name!r} is {array.ndim}-d {array.dtype}")
            # The cross-validation curve is a record (a lambda can score inf); the rest estimates.
            estimates = array.dtype.kind == "f" and not name.startswith("cv_")
            if estimates and not np.isfinite(array).all():
                raise RidgeInputError(f"model array {name!r} holds NaN or infinite values")
        try:
            solver = str(arrays["solver"])
            inverse = _DOWNDATE_KEYS["inverse_factor"] in arrays
            form: DowndateForm = "inverse_factor" if inverse else "complement"
            if solver not in ("primal", "kernel"):
                raise RidgeInputError(f"unknown solver {solver!r} in model arrays")
            cv = None
            if "cv_lambdas" in arrays:
                loo, block = arrays.get("cv_loo_mse_deg2"), arrays.get("cv_block_mse_deg2")
                cv = CVCurve(
                    lambdas=np.asarray(arrays["cv_lambdas"], dtype=np.float64),
                    loo_mse_deg2=None if loo is None else np.asarray(loo, np.float64),
                    gcv_mse_deg2=np.asarray(arrays["cv_gcv_mse_deg2"], dtype=np.float64),
                    block_mse_deg2=None if block is None else np.asarray(block, np.float64),
                    criterion=cast(Criterion, str(arrays["cv_criterion"])),
                    stride=int(arrays.get("cv_stride", 1)),
                )
            model = cls(
                lam=float(arrays["lam"]),
                feature_mean=arrays["feature_mean"],
                feature_std=arrays["feature_std"],
                angle_mean_deg=float(arrays["angle_mean_deg"]),
                angle_std_deg=float(arrays["angle_std_deg"]),
                weights_z=arrays["weights_z"],
                constant=arrays["constant"],
                kept=arrays["kept"],
                solver=cast(Literal["primal", "kernel"], solver),
                cv=cv,
                downdate_basis=arrays.get(_DOWNDATE_KEYS[form]),
                downdate_weights_z=arrays.get("downdate_weights_z"),
                downdate_form=form,
            )
        except KeyError as err:
            raise RidgeInputError(f"model arrays lack {err.args[0]!r}") from err
        stored_raw = np.asarray(arrays["weights_raw"], dtype=np.float64)
        scale = np.max(np.abs(model.weights_raw), initial=0.0) + 1e-300
        if stored_raw.shape != model.weights_raw.shape or not (
            np.max(np.abs(stored_raw - model.weights_raw), initial=0.0) <= 1e-12 * scale
            and abs(float(arrays["intercept_deg"]) - model.intercept_deg)
            <= 1e-9 * (1.0 + abs(model.intercept_deg))
        ):
            raise RidgeInputError("model arrays are inconsistent: raw weights do not match")
        return model


def _validated(X: npt.ArrayLike, y: npt.ArrayLike) -> tuple[Float64Array, Float64Array]:
    """X as C-ordered float64 (frames, features) and y as float64 (frames,), all finite."""
    Xa = np.ascontiguousarray(X, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if Xa.ndim != 2 or Xa.shape[0] < 2 or Xa.shape[1] < 1:
        raise RidgeInputError(f"features must be (frames >= 2, features >= 1), got {Xa.shape}")
    if ya.shape != (Xa.shape[0],):
        raise RidgeInputError(f"angle must have shape ({Xa.shape[0]},), got {ya.shape}")
    for name, arr in (("features", Xa), ("angle", ya)):
        if np.isfinite(arr.sum()):  # NaN and inf survive a sum: one pass, no n x p mask
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            first = np.argwhere(bad)[0]
            raise RidgeInputError(
                f"{name} contain {int(bad.sum())} NaN or infinite values (first at index "
                f"{tuple(int(i) for i in first)}); drop those frames or lost points before fitting"
            )
    return Xa, ya


def _cholesky_fit(
    Z: Float64Array, t: Float64Array, lam: float, kernel: bool, keep_downdate: bool
) -> tuple[Float64Array, Float64Array | None, DowndateForm]:
    """z-space weights at a fixed lambda: one Cholesky of the smaller regularized Gram matrix.

    With ``keep_downdate`` also the downdate factor, from the same Cholesky (no
    eigendecomposition): primal, B = C^-T (C C^T = Z^T Z + lam I, one triangular inverse,
    about a third of a Gram product's flops at 2000 features), so that M = B B^T; kernel,
    B = Z^T L^-T (L L^T = Z Z^T + lam I), so that M = (I - Z^T (Z Z^T + lam I)^-1 Z) / lam =
    (I - B B^T) / lam, features x frames.
    """
    gram = Z @ Z.T if kernel else Z.T @ Z
    gram.flat[:: gram.shape[0] + 1] += lam
    # The transpose is an F-ordered view of the symmetric product: factored in place, no copy.
    try:
        factor = sla.cho_factor(gram.T, lower=True, overwrite_a=True, check_finite=False)
    except np.linalg.LinAlgError:  # lam too small for the rounding of a singular Gram matrix
        raise RidgeInputError(
            f"the ridge system is not positive definite at lambda {lam:g}: use a larger lambda"
        ) from None
    if kernel:
        alpha: Float64Array = sla.cho_solve(factor, t, check_finite=False)
        if not keep_downdate:
            return Z.T @ alpha, None, "complement"
        l_inv_z = sla.solve_triangular(factor[0], Z, lower=True, check_finite=False)
        return Z.T @ alpha, l_inv_z.T, "complement"
    w: Float64Array = sla.cho_solve(factor, Z.T @ t, check_finite=False)
    if not keep_downdate:
        return w, None, "inverse_factor"
    inverse, info = lapack.dtrtri(factor[0], lower=1, overwrite_c=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"triangular inverse failed (info={info})")
    # dtrtri leaves the strict upper triangle as it was (the Gram product's): clear it in place,
    # column by column of the F-ordered result (np.tril would build a second 32 MB array).
    for j in range(1, inverse.shape[1]):
        inverse[:j, j] = 0.0
    return w, inverse.T, "inverse_factor"


def fit_ridge(
    X: npt.ArrayLike,
    y: npt.ArrayLike,
    lam: float | Literal["auto"] = DEFAULT_LAMBDA,
    *,
    solver: Solver = "auto",
    lam_grid: npt.ArrayLike | None = None,
    criterion: Criterion = "loo",
    block_frames: int = 63,
    gap_frames: int = 0,
    keep_downdate: bool = False,
    select_frames: int | None = None,
    common_scale: bool = False,
    tick: Callable[[], None] | None = None,
) -> RidgeModel:
    """Fit the angle (degrees, frames) on the features (frames x features), as the paper does.

    Features and angle are z-scored with their own statistics (population std); constant
    columns get weight 0. ``common_scale`` divides every varying feature by one scale instead,
    the root mean square of their standard deviations, so that ``lam`` penalises the raw
    weights alike (``lam * s^2 * |w_raw|^2``); cross-validation and the downdate keep it.
    ``lam`` is the ridge penalty on the z-scored problem (the paper's 10),
    or ``"auto"`` to choose it from ``lam_grid`` (default ``default_lambda_grid()``) by
    ``criterion``: ``"loo"`` (exact leave-one-frame-out, optimistic on time series, see the
    module docstring), ``"gcv"``, or ``"block"`` (exact leave-``block_frames``-out with
    ``gap_frames`` also withheld on each side). ``solver="auto"`` picks primal when there are no
    more varying features than frames, else kernel; both give the same weights.

    ``select_frames`` (default None: every frame scores): with at least twice this many frames,
    ``"auto"`` scores the grid on every k-th frame (k = frames // select_frames;
    ``block_frames`` and ``gap_frames`` still count frames of the full stream), each lambda at
    its equivalent on the subsample (ridge_cv.select_on_subsample), then fits all frames at the
    chosen lambda; ``cv.stride`` records k. Much cheaper on long calibrations, but the subsample
    has fewer frames than features where all frames have more, and it then prefers far more
    regularization: measured unfaithful (docs/ridge.md), so opt in knowingly.

    A fixed lambda costs one Gram product and one Cholesky, and ``keep_downdate`` adds one
    triangular inverse (primal) or triangular solve (kernel) on top. ``"auto"`` on a subsample
    adds the eigendecomposition of the subsample's frames x frames kernel (at most
    2 * select_frames frames) and reports all curves. ``"auto"`` on all frames costs an
    eigendecomposition of the smaller Gram matrix instead (plus, in primal form, the product
    Z V for the leverages) and reports all curves, except ``"gcv"`` without ``keep_downdate``:
    one tridiagonal reduction, the GCV curve only. The downdate factor is features x r (r =
    the varying features for a primal fit, or the smaller dimension after an eigendecomposition
    or a kernel fit).

    ``tick``: called as block CV on every frame works through its held-out blocks, so that a
    caller can cancel a long fit by raising from it.
    """
    Xa, ya = _validated(X, y)
    n, p = Xa.shape
    auto = isinstance(lam, str)
    if auto and lam != "auto":
        raise RidgeInputError(f"lam must be a positive number or 'auto', got {lam!r}")
    numeric = isinstance(lam, int | float) and not isinstance(lam, bool)
    if not auto and not (numeric and 0.0 < float(lam) < np.inf):
        raise RidgeInputError(f"lam must be a positive number or 'auto', got {lam!r}")
    if solver not in ("auto", "primal", "kernel"):
        raise RidgeInputError(f"solver must be 'auto', 'primal' or 'kernel', got {solver!r}")
    if criterion not in ("loo", "gcv", "block"):
        raise RidgeInputError(f"criterion must be 'loo', 'gcv' or 'block', got {criterion!r}")
    if block_frames < 1 or gap_frames < 0:
        raise RidgeInputError("block_frames must be >= 1 and gap_frames >= 0")
    integer = isinstance(select_frames, int | np.integer) and not isinstance(select_frames, bool)
    if select_frames is not None and not (integer and select_frames >= 3):
        raise RidgeInputError(f"select_frames must be None or an int >= 3, not {select_frames!r}")
    if auto and n < 3:
        raise RidgeInputError("choosing lambda by cross-validation needs at least 3 frames")

    feature_mean = Xa.mean(axis=0)
    Z = Xa - feature_mean  # the one n x p working copy; Xa is never modified
    feature_std = np.sqrt(np.einsum("ij,ij->j", Z, Z) / n)
    constant = feature_std <= _CONSTANT_RTOL * np.abs(feature_mean)
    if constant.all():
        raise RidgeInputError("no feature varies over the calibration: are the points tracked?")
    feature_std[constant] = 1.0
    if common_scale:
        feature_std[~constant] = np.sqrt(np.mean(feature_std[~constant] ** 2))
    Z /= feature_std
    Zv = Z if not constant.any() else np.ascontiguousarray(Z[:, ~constant])

    angle_mean = float(ya.mean())
    angle_std = float(np.sqrt(np.mean((ya - angle_mean) ** 2)))
    if angle_std <= _CONSTANT_RTOL * abs(angle_mean):
        raise RidgeInputError("the angle does not vary over the calibration: move the wrist")
    t = (ya - angle_mean) / angle_std

    q = Zv.shape[1]
    kernel = q > n if solver == "auto" else solver == "kernel"
    cv = None
    factor: Float64Array | None = None
    form: DowndateForm = "complement"
    select = None if select_frames is None else int(select_frames)
    stride = selection_stride(n, select) if auto else 1
    if auto and stride > 1:
        cv = select_on_subsample(
            Zv, t, lambda_grid(lam_grid), criterion, block_frames, gap_frames, angle_std**2, stride
        )
        lam_value = float(cv.lambdas[cv.best_index])
        w_v, factor, form = _cholesky_fit(Zv, t, lam_value, kernel, keep_downdate)
    elif auto and criterion == "gcv" and not keep_downdate:
        cv, weights_at = gcv_tridiagonal(Zv, t, kernel, lambda_grid(lam_grid), angle_std**2)
        lam_value = float(cv.lambdas[cv.best_index])
        w_v = weights_at(lam_value)
    elif auto:
        spec = Spectrum.of(Zv, t, kernel)
        grid = lambda_grid(lam_grid)
        cv = cv_curve(spec, t, grid, criterion, block_frames, gap_frames, angle_std**2, tick)
        lam_value = float(cv.lambdas[cv.best_index])
        w_v = spec.weights(lam_value)
        if keep_downdate:  # the eigenvectors are there: the factor costs one product
            factor = spec.downdate_basis(lam_value)
    else:
        lam_value = float(lam)
        w_v, factor, form = _cholesky_fit(Zv, t, lam_value, kernel, keep_downdate)
    basis = factor
    if factor is not None and constant.any():  # constant features: zero rows of the factor
        basis = np.zeros((p, factor.shape[1]))
        basis[~constant] = factor

    weights_z = np.zeros(p)
    weights_z[~constant] = w_v
    return RidgeModel(
        lam=lam_value,
        feature_mean=feature_mean,
        feature_std=feature_std,
        angle_mean_deg=angle_mean,
        angle_std_deg=angle_std,
        weights_z=weights_z,
        constant=constant,
        kept=np.ones(p, dtype=np.bool_),
        solver="kernel" if kernel else "primal",
        cv=cv,
        downdate_basis=basis,
        downdate_weights_z=weights_z if keep_downdate else None,
        downdate_form=form,
    )
