"""Choosing the ridge lambda by cross-validation, from one factorization per fit.

``fit_ridge(..., lam="auto")`` (ridge.py) scores every lambda of a grid with one of three
criteria, all exact for the quantity the brute-force tests refit (column scales held at the
calibration statistics, the mean refit because the hat matrix carries its 1/n term):

- ``"loo"``: leave one frame out; ``"gcv"``: LOO with every leverage replaced by the mean;
  ``"block"``: leave contiguous blocks out (optionally with a gap each side, "h-block" CV).
- From ONE eigendecomposition of the smaller Gram matrix (``Spectrum``), O(n r) per lambda, or,
  for GCV alone, one tridiagonal reduction without eigenvectors (``gcv_tridiagonal``). Block
  CV adds a small system per block and lambda, or, where spans are long against the features,
  one eigendecomposition per fold instead (``block_squares`` takes the cheaper).

On a long calibration both still cost a full eigendecomposition (or tridiagonal reduction) of a
features x features matrix, several times a plain primal solve. ``select_on_subsample`` scores
the grid on every k-th frame instead: consecutive frames at 63 Hz are near duplicates, so the
subsample sees the same motion, and its frames x frames kernel is small (a few hundred frames),
so its eigendecomposition costs a fraction of the Gram product. The ridge data term is a sum
over frames, so a penalty ``lam`` on all n frames corresponds to ``lam * n_s / n`` on the n_s
frames of the subsample: each grid lambda (a full-data penalty) is scored at that equivalent,
and the fit on all frames then uses the chosen grid lambda itself.

That equivalence holds for duplicated frames, not for these ones: measured on simulated
calibrations (1512 frames x 712-738 features, every 3rd frame, 4 seeds), the subsample chose
LOO lambdas 3.8-110x larger than all frames did and its models' test RMSE was worse on average
(3.74 -> 5.12 deg); unscaled (lam_s used as is) it was still worse. Its 504 frames are fewer
than the features where all 1512 are more: a different regime (with every 2nd frame, 756 >
712, LOO came within one grid step). So it is an opt-in (``select_frames``), not the default.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal, TypeAlias

import numpy as np
import numpy.typing as npt
import scipy.linalg as sla
from scipy.linalg import blas, lapack

from hal.errors import InputError

Float64Array: TypeAlias = npt.NDArray[np.float64]
Criterion: TypeAlias = Literal["loo", "gcv", "block"]

# Divide and conquer: the fastest LAPACK driver for all eigenvectors measured here (2000 x 2000:
# about 1.0 s, MRRR "evr" 1.1-1.2 s). Its deflation would pay off on numerically low-rank data,
# but tracked points carry sub-pixel noise, so their spectrum has a full-rank tail: no gain seen.
_EIGH_DRIVER = "evd"


class RidgeInputError(InputError, ValueError):
    """Calibration data or a model cannot be used as given (shape, NaN, no variation)."""


def default_lambda_grid(lo: float = 1e-2, hi: float = 1e5, num: int = 25) -> Float64Array:
    """Log-spaced lambdas for ``lam="auto"`` (by default 25 from 0.01 to 1e5, 0.29 decades
    apart: neither the paper's 10 nor the common scale's 300 lies on it)."""
    if not (0.0 < lo < hi and np.isfinite(hi)) or num < 2:
        raise RidgeInputError(f"need 0 < lo < hi and num >= 2, got lo={lo}, hi={hi}, num={num}")
    return np.logspace(np.log10(lo), np.log10(hi), num)


def lambda_grid(lam_grid: npt.ArrayLike | None) -> Float64Array:
    """The lambdas to try, sorted and unique (``default_lambda_grid()`` if None)."""
    grid = default_lambda_grid() if lam_grid is None else np.asarray(lam_grid, np.float64)
    if grid.ndim != 1 or grid.size < 1 or not np.all((grid > 0) & np.isfinite(grid)):
        raise RidgeInputError("lam_grid must be a 1-D array of positive finite lambdas")
    return np.unique(grid)


@dataclass(frozen=True, eq=False)
class CVCurve:
    """Cross-validated error for every lambda of the grid, in degrees squared."""

    lambdas: Float64Array
    """The grid, as penalties on all the calibration frames (what the final fit uses)."""
    loo_mse_deg2: Float64Array | None
    """Exact leave-one-frame-out mean squared error (optimistic on a time series); None when
    the fast GCV route chose lambda (it computes no leverages)."""
    gcv_mse_deg2: Float64Array
    """Generalized cross-validation: LOO with every leverage replaced by the mean leverage."""
    block_mse_deg2: Float64Array | None
    """Exact leave-one-block-out error, if it was computed (``criterion="block"``)."""
    criterion: Criterion
    stride: int = 1
    """The curves were computed on every ``stride``-th frame (1: all frames), each lambda
    scored at its equivalent on that subsample, ``lambda * n_subsample / n``."""

    @property
    def scores(self) -> Float64Array:
        """The curve that chose lambda."""
        curve = {
            "loo": self.loo_mse_deg2,
            "gcv": self.gcv_mse_deg2,
            "block": self.block_mse_deg2,
        }[self.criterion]
        if curve is None:
            raise RidgeInputError(f"criterion is {self.criterion!r} but its curve is not stored")
        return curve

    @property
    def best_index(self) -> int:
        """Index of the lowest error; among equal errors the largest lambda (the safer model)."""
        s = self.scores
        return int(s.size - 1 - np.argmin(s[::-1]))

    @property
    def at_grid_edge(self) -> bool:
        """True if the best lambda is the grid's first or last: widen the grid and refit."""
        return self.best_index in (0, self.lambdas.size - 1)


@dataclass(frozen=True, eq=False)
class Spectrum:
    """The one factorization that serves every lambda: H(lam) = 1/n + R diag(phi(lam)) R^T.

    Primal (Gram G = Z^T Z = V diag(s2) V^T): rows R = Z V, phi = 1/(s2 + lam), proj = V^T Z^T t.
    Kernel (K = Z Z^T = U diag(s2) U^T): rows R = U, phi = s2/(s2 + lam), proj = U^T t.
    In both, the in-sample fit is R (phi * proj) and the leverages are (R * R) phi + 1/n.
    """

    kernel: bool
    s2: Float64Array
    vectors: Float64Array  # V (primal) or U (kernel)
    rows: Float64Array  # Z V (primal) or U (kernel), frames x r
    proj: Float64Array
    Z: Float64Array

    @classmethod
    def of(cls, Z: Float64Array, t: Float64Array, kernel: bool) -> Spectrum:
        # The Gram product is symmetric; handing LAPACK its transpose (an F-ordered view of the
        # same buffer) with overwrite_a avoids a copy of a matrix that can be 32 MB.
        gram = Z @ Z.T if kernel else Z.T @ Z
        s2, vectors = sla.eigh(
            gram.T, lower=True, overwrite_a=True, check_finite=False, driver=_EIGH_DRIVER
        )
        s2 = np.maximum(s2, 0.0)  # rounding can leave tiny negative eigenvalues
        if kernel:
            return cls(True, s2, vectors, vectors, vectors.T @ t, Z)
        return cls(False, s2, vectors, Z @ vectors, vectors.T @ (Z.T @ t), Z)

    def phi(self, lams: Float64Array) -> Float64Array:
        """r x L filter factors for a batch of lambdas."""
        denom = self.s2[:, None] + lams[None, :]
        return (self.s2[:, None] / denom) if self.kernel else (1.0 / denom)

    def weights(self, lam: float) -> Float64Array:
        """z-space weights (Z^T Z + lam I)^-1 Z^T t at one lambda."""
        if self.kernel:
            return self.Z.T @ (self.vectors @ (self.proj / (self.s2 + lam)))
        return self.vectors @ (self.proj / (self.s2 + lam))

    def downdate_basis(self, lam: float) -> Float64Array:
        """B with (Z^T Z + lam I)^-1 = (I - B B^T) / lam, features x r."""
        if self.kernel:
            return self.Z.T @ (self.vectors / np.sqrt(self.s2 + lam))
        return self.vectors * np.sqrt(self.s2 / (self.s2 + lam))


def check_blocks(n: int, block_frames: int, gap_frames: int) -> list[tuple[slice, slice]]:
    """(left-out span, scored span inside it) for each contiguous block of frames."""
    out = []
    for start in range(0, n, block_frames):
        stop = min(n, start + block_frames)
        lo, hi = max(0, start - gap_frames), min(n, stop + gap_frames)
        if hi - lo >= n - 1:
            raise RidgeInputError(
                f"block CV leaves too few frames to train: {n} frames, block {block_frames}, "
                f"gap {gap_frames}"
            )
        out.append((slice(lo, hi), slice(start - lo, stop - lo)))
    return out


def cv_curve(
    spec: Spectrum,
    t: Float64Array,
    lams: Float64Array,
    criterion: Criterion,
    block_frames: int,
    gap_frames: int,
    angle_var: float,
    tick: Callable[[], None] | None = None,
) -> CVCurve:
    """LOO, GCV and optionally block CV for every lambda, from the spectrum alone.

    `tick` is called after each batch of held-out blocks (block CV can take a minute on a long
    calibration): a caller that must stay cancellable raises from it."""
    n = t.shape[0]
    phi = spec.phi(lams)
    resid = t[:, None] - spec.rows @ (spec.proj[:, None] * phi)
    block = None
    if criterion == "block":
        blocks = check_blocks(n, block_frames, gap_frames)
        sq = block_squares(spec, t, resid, phi, lams, blocks, tick=tick)
        block = sq / n * angle_var
    lev = (spec.rows * spec.rows) @ phi + 1.0 / n
    with np.errstate(divide="ignore", invalid="ignore"):
        loo_res = np.where(lev < 1.0, resid / (1.0 - lev), np.inf)
    loo = np.mean(loo_res * loo_res, axis=0) * angle_var
    gcv = np.mean(resid * resid, axis=0) / (1.0 - np.mean(lev, axis=0)) ** 2 * angle_var
    return CVCurve(lams, loo, gcv, block, criterion)


BlockRoute: TypeAlias = Literal["auto", "woodbury", "refit"]
# Flops of an eigendecomposition with vectors (LAPACK's divide and conquer), in units of q^3.
_EIGH_FLOPS = 10.0


@dataclass(frozen=True)
class _Tiles:
    """The frames cut at every span's and scored part's ends, so each span is a run of tiles.

    Neighbouring spans overlap (with gaps as long as the blocks, a span is three blocks and
    shares two with the next), so the hat matrix's entries between two tiles serve every span
    that holds both. Each tile's strip, its entries against itself and the tiles before it
    that share a span with it, is computed once per lambda instead of once per span: a third
    of the products at equal blocks and gaps."""

    edges: tuple[int, ...]  # tile k is frames edges[k]:edges[k + 1]
    runs: tuple[tuple[int, int], ...]  # span f is tiles runs[f][0] up to runs[f][1] (excluded)
    strip_start: tuple[int, ...]  # the first tile that shares a span with tile k

    @classmethod
    def of(cls, blocks: list[tuple[slice, slice]]) -> _Tiles:
        cuts = {c for span, part in blocks for c in (span.start, span.stop)}
        cuts |= {span.start + part.start for span, part in blocks}
        cuts |= {span.start + part.stop for span, part in blocks}
        edges = tuple(sorted(cuts))
        index = {edge: k for k, edge in enumerate(edges)}
        runs = tuple((index[span.start], index[span.stop]) for span, _ in blocks)
        strip_start = list(range(len(edges) - 1))
        for first, last in runs:
            for k in range(first, last):
                strip_start[k] = min(strip_start[k], first)
        return cls(edges, runs, tuple(strip_start))

    def strip_entries(self) -> int:
        e = self.edges
        return sum((e[k + 1] - e[k]) * (e[k + 1] - e[s]) for k, s in enumerate(self.strip_start))


def cheaper_block_route(
    spec: Spectrum, n_lambdas: int, blocks: list[tuple[slice, slice]]
) -> Literal["woodbury", "refit"]:
    """The route `block_squares` takes on "auto": the fewer flops (refit: primal fits only).

    The measured speeds differ from the flop counts (`python -m bench.bench_hblock` shows
    both routes' times beside this choice)."""
    if spec.kernel:
        return "woodbury"
    r = spec.rows.shape[1]
    spans = [span.stop - span.start for span, _ in blocks]
    products = 2.0 * r * _Tiles.of(blocks).strip_entries()
    woodbury = n_lambdas * (products + sum(m**3 / 3.0 for m in spans))
    refit = sum(_EIGH_FLOPS * r**3 + 2.0 * m * r * r for m in spans)
    return "woodbury" if woodbury <= refit else "refit"


def block_squares(
    spec: Spectrum,
    t: Float64Array,
    resid: Float64Array,
    phi: Float64Array,
    lams: Float64Array,
    blocks: list[tuple[slice, slice]],
    route: BlockRoute = "auto",
    tick: Callable[[], None] | None = None,
) -> Float64Array:
    """Summed squared held-out residuals of every lambda, each block refit without its span.

    Two exact routes; "auto" takes the cheaper by flop count:
    - "woodbury": leaving out a set S, its held-out residuals are (I - H_SS)^-1 r_S (exact for
      any quadratic penalty), one m x m system per block and lambda (m the span's frames),
      assembled from tile strips shared by overlapping spans (`_Tiles`);
    - "refit" (primal only): each block's span is taken off the Gram matrix, re-centred on the
      frames left, and that fold's own eigendecomposition serves every lambda. It does not grow
      with the grid, so it wins once spans are long against the features.
    Only the scored part of each span (the block without its gaps) counts. `tick` is called
    after each block (refit) or each lambda (woodbury).
    """
    if route == "auto":
        route = cheaper_block_route(spec, lams.size, blocks)
    if route == "woodbury":
        return _woodbury_squares(spec.rows, resid, phi, blocks, _Tiles.of(blocks), tick)
    if spec.kernel:
        raise RidgeInputError("the refit route of block CV is for primal fits")
    gram = (spec.vectors * spec.s2) @ spec.vectors.T  # Z^T Z from its spectrum
    g = spec.vectors @ spec.proj  # Z^T t
    sq = np.zeros(lams.size)
    for span, part in blocks:
        sq += _refit_block(spec.Z, t, gram, g, lams, span, part.start, part.stop)
        if tick is not None:
            tick()
    return sq


def _woodbury_squares(
    rows: Float64Array,
    resid: Float64Array,
    phi: Float64Array,
    blocks: list[tuple[slice, slice]],
    tiles: _Tiles,
    tick: Callable[[], None] | None,
) -> Float64Array:
    """The "woodbury" route of `block_squares`: (I - H_SS) e = r_S for every span and lambda.

    H = 1/n + A A^T with A = rows * sqrt(phi) (phi > 0), so each tile's strip is one product of
    A's rows. Only the lower triangle of each system is filled in: the Cholesky solve reads no
    more (I - H_SS is positive definite: a span always leaves frames to train on)."""
    n = rows.shape[0]
    e = tiles.edges
    sq = np.zeros(phi.shape[1])
    scaled = np.empty_like(rows)
    for k in range(phi.shape[1]):
        np.multiply(rows, np.sqrt(phi[:, k]), out=scaled)
        strips: dict[int, Float64Array] = {}
        for (span, part), (first, last) in zip(blocks, tiles.runs, strict=True):
            for done in [j for j in strips if j < first]:
                del strips[done]  # spans move forward: no later span holds this tile
            m = span.stop - span.start
            system = np.zeros((m, m), order="F")
            for j in range(first, last):
                strip = strips.get(j)
                if strip is None:
                    # SciPy's BLAS, as the solve below: NumPy's is another library with its
                    # own thread pool, and alternating between two pools of spinning workers
                    # made this loop three times slower on two threads. Transposed views of
                    # the C-ordered rows are what Fortran BLAS reads without a copy.
                    head = e[tiles.strip_start[j]]
                    tile, rest = scaled[e[j] : e[j + 1]], scaled[head : e[j + 1]]
                    strip = blas.dgemm(1.0, tile.T, rest.T, trans_a=1)  # tile @ rest.T
                    strips[j] = strip
                top, bottom = e[j] - span.start, e[j + 1] - span.start
                system[top:bottom, :bottom] = strip[:, span.start - e[tiles.strip_start[j]] :]
            system *= -1.0
            system -= 1.0 / n
            system.flat[:: m + 1] += 1.0
            _, x, info = lapack.dposv(system, resid[span, k], lower=1, overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"a held-out block's system is singular (info={info})")
            held_out = x[part]
            sq[k] += float(held_out @ held_out)
        if tick is not None:
            tick()
    return sq


def _refit_block(
    Z: Float64Array,
    t: Float64Array,
    gram: Float64Array,
    g: Float64Array,
    lams: Float64Array,
    span: slice,
    lo: int,
    hi: int,
) -> Float64Array:
    """Squared residuals (one per lambda) of span[lo:hi], fitted on every frame outside span.

    Z and t are centred over all frames, so the frames left sum to minus the span's."""
    z_out, t_out = Z[span], t[span]
    n_train = t.shape[0] - z_out.shape[0]
    mu = -z_out.sum(axis=0) / n_train
    tau = -float(t_out.sum()) / n_train
    gram_train = gram - z_out.T @ z_out - n_train * np.outer(mu, mu)
    g_train = g - z_out.T @ t_out - n_train * tau * mu
    s2, vectors = sla.eigh(gram_train, overwrite_a=True, check_finite=False, driver=_EIGH_DRIVER)
    s2 = np.maximum(s2, 0.0)
    rows = (z_out[lo:hi] - mu) @ vectors
    coef = (vectors.T @ g_train)[:, None] / (s2[:, None] + lams[None, :])
    e = t_out[lo:hi, None] - tau - rows @ coef
    sq: Float64Array = np.sum(e * e, axis=0)
    return sq


def selection_stride(n: int, select_frames: int | None) -> int:
    """Every how many frames lambda is selected: 1 (all) below 2 * ``select_frames`` frames.

    Above, ``n // select_frames``, so the subsample keeps between ``select_frames`` and
    ``2 * select_frames - 1`` frames: never fewer than asked for.
    """
    if select_frames is None or n < 2 * select_frames:
        return 1
    return n // select_frames


def select_on_subsample(
    Z: Float64Array,
    t: Float64Array,
    lams: Float64Array,
    criterion: Criterion,
    block_frames: int,
    gap_frames: int,
    angle_var: float,
    stride: int,
) -> CVCurve:
    """The curves of ``cv_curve`` on frames 0, stride, 2 stride, ... (exact on that subsample).

    ``Z`` and ``t`` are the full calibration, z-scored with its statistics; the subsample keeps
    those column scales and is re-centred on its own mean (its intercept is refit, as the full
    CV refits it). ``lams`` are full-data penalties, each scored at ``lam * n_s / n``; the
    returned curve is indexed by ``lams`` themselves. ``block_frames`` and ``gap_frames`` count
    frames of the full stream: a block becomes ``round(block_frames / stride)`` subsample
    frames (at least 1), and the gap is rounded up, so that it withholds at least as much time
    on each side as asked for.
    """
    n = t.shape[0]
    Zs = Z[::stride]
    Zs = Zs - Zs.mean(axis=0)  # a fresh (n_s, q) array: Z itself is left alone
    ts = t[::stride] - t[::stride].mean()
    n_s = ts.shape[0]
    block_s = max(1, round(block_frames / stride))
    gap_s = -(-gap_frames // stride)
    if criterion == "block":
        check_blocks(n_s, block_s, gap_s)  # a clear error before the factorization
    spec = Spectrum.of(Zs, ts, kernel=Zs.shape[1] > n_s)
    curve = cv_curve(spec, ts, lams * (n_s / n), criterion, block_s, gap_s, angle_var)
    return replace(curve, lambdas=lams, stride=stride)


def gcv_tridiagonal(
    Z: Float64Array, t: Float64Array, kernel: bool, lams: Float64Array, angle_var: float
) -> tuple[CVCurve, Callable[[float], Float64Array]]:
    """Exact GCV for every lambda from one tridiagonal reduction, without eigenvectors.

    GCV needs only the residual norm and tr(H). Reflect the right-hand side s (Z^T t primal,
    t kernel) onto e1 with a Householder P0, and reduce P0 A P0 (A the smaller Gram matrix) to
    T = Q^T P0 A P0 Q with LAPACK's lower-triangle sytrd, whose Q leaves e1 alone. Then
    (A + lam I)^-1 s = sigma beta P0 Q x with x = (T + lam I)^-1 e1: one O(m) tridiagonal solve
    per lambda gives the residual norm, the eigenvalues of T (no vectors, O(m^2)) give tr(H).
    This skips the eigenvectors and the Z V product that leave-one-out needs, which is most of
    an eigendecomposition's time at the paper's 3000 x 2000.
    """
    n = t.shape[0]
    gram = Z @ Z.T if kernel else Z.T @ Z
    s = t if kernel else Z.T @ t
    m = s.shape[0]
    beta = float(np.linalg.norm(s))
    a = gram.T  # F-ordered view of the symmetric product: LAPACK works on it in place
    sigma, gamma, v = 1.0, 0.0, np.zeros(m)
    if beta > 0.0:
        sign = 1.0 if s[0] >= 0.0 else -1.0
        sigma = -sign  # P0 s = sigma beta e1
        v = s.copy()
        v[0] += sign * beta
        gamma = 2.0 / float(v @ v)
        u = gamma * (a @ v)
        # P0 A P0 = A - v w^T - w v^T with w = u - (gamma v.u / 2) v, on the lower triangle.
        a = blas.dsyr2(-1.0, v, u - 0.5 * gamma * float(v @ u) * v, lower=1, a=a, overwrite_a=1)
    lwork = int(lapack.dsytrd_lwork(m, lower=1)[0])
    c, d, e, tau, info = lapack.dsytrd(a, lower=1, lwork=lwork, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"tridiagonal reduction failed (info={info})")
    s2 = np.maximum(sla.eigvalsh_tridiagonal(d, e, lapack_driver="sterf", check_finite=False), 0)
    e1 = np.zeros((m, 1))
    e1[0] = 1.0

    def solve(lam: float) -> Float64Array:
        if m == 1:  # the LAPACK wrapper rejects an empty off-diagonal
            return np.array([1.0 / (float(d[0]) + lam)])
        x: Float64Array
        _, _, x, info = lapack.dptsv(d + lam, e, e1)
        if info != 0:
            raise np.linalg.LinAlgError(f"T + lam I is not positive definite (info={info})")
        return x[:, 0]

    t_sq = float(t @ t)
    gcv = np.empty(lams.size)
    for k, lam in enumerate(lams):
        x = solve(float(lam))
        if kernel:  # t - K (K + lam)^-1 t = lam (K + lam)^-1 t
            rss = (lam * beta) ** 2 * float(x @ x)
        else:  # |t - Z w|^2 = |t|^2 - s.w - lam |w|^2
            rss = max(0.0, t_sq - beta**2 * (x[0] + lam * float(x @ x)))
        dof = 1.0 + float(np.sum(s2 / (s2 + lam)))
        gcv[k] = rss / n / (1.0 - dof / n) ** 2 * angle_var

    def weights(lam: float) -> Float64Array:
        y = sigma * beta * solve(lam)
        for i in range(m - 2, -1, -1):  # Q = H(0) ... H(m-2); H(i) has v = (0.., 1, c[i+2:, i])
            tail = c[i + 2 :, i]
            coef = tau[i] * (y[i + 1] + tail @ y[i + 2 :])
            y[i + 1] -= coef
            y[i + 2 :] -= coef * tail
        y -= gamma * float(v @ y) * v
        return Z.T @ y if kernel else y

    return CVCurve(lams, None, gcv, None, "gcv"), weights
