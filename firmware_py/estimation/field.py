"""Field features: the points' displacement as a smooth field on a coarse grid, fitted robustly.

The paper regresses the angle on every point's x and y. Those features carry each point's own
tracking error straight into the angle, and the fitted weights (large, of both signs, on
neighbouring points) amplify it: a few points sliding off their tissue as speckle renews move
the estimate by degrees (docs/drift.md). Muscle deforms smoothly, so the displacement that
carries the angle is smooth too. Here each frame's displacements from the calibration's mean
positions are fitted by a bilinear field on a grid of nodes over the points' bounding box:

- least squares with a first-difference smoothness penalty (nodes with few or no points take
  their neighbours' values, so the system is never singular);
- then a few reweightings that down-weight points far from the field (Huber weights at
  `huber_k` times the robust residual scale), so points that have drifted off their tissue,
  or are about to be lost, barely move it;
- lost points get weight 0: no model downdate is needed, the features keep their meaning.

The features are the nodes' x and y displacements (2 per node), optionally with the healthy
points' common translation removed first (`relative`, as for point features). Each point
touches four nodes; the normal equations are assembled with `np.bincount` from 16 products per
point. The first pass's matrix is kept while the set of healthy points stays the same, and a
reweighting only subtracts the share of the points it down-weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.linalg import lapack

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]

# Keeps the normal equations positive definite even with every point lost (the smoothness
# penalty alone leaves the common value free). Small against any point's weight (~0.25).
_TIKHONOV = 1e-6


@dataclass(frozen=True)
class FieldConfig:
    """How the displacement field is fitted (docs/drift.md measures the choices)."""

    grid_x: int = 8  # nodes across the points' bounding box
    grid_y: int = 8  # nodes down it
    smoothness: float = 1.0  # weight of the squared difference between neighbouring nodes
    robust_iterations: int = 2  # reweightings after the first fit (0 = plain least squares)
    huber_k: float = 1.5  # residuals beyond this many robust scales are down-weighted

    def __post_init__(self) -> None:
        if self.grid_x < 2 or self.grid_y < 2:
            grid = f"{self.grid_x}x{self.grid_y}"
            raise ValueError(f"the field grid needs >= 2 nodes each way (got {grid})")
        if self.smoothness < 0 or self.robust_iterations < 0 or self.huber_k <= 0:
            raise ValueError("field smoothness and robust_iterations must be >= 0, huber_k > 0")


@dataclass(frozen=True)
class FieldFit:
    nodes: FloatArray  # (nodes, 2) displacements
    residual: FloatArray  # (points, 2) each point's displacement minus the field's there
    distance: FloatArray  # (points,) the residuals' lengths
    limit: float  # the last reweighting's Huber limit (px); inf without reweighting


class DisplacementField:
    """Feature map: kept points (and their health) to the fitted nodes' displacements."""

    def __init__(
        self, reference: FloatArray, config: FieldConfig = FieldConfig(), relative: bool = True
    ) -> None:
        """`reference`: (points, 2) calibration mean positions, the zero of the displacement."""
        self.reference = np.asarray(reference, dtype=np.float64)
        self.config = config
        self.relative = relative
        nx, ny = config.grid_x, config.grid_y
        self.n_nodes = nx * ny
        lo = self.reference.min(axis=0)
        span = np.maximum(self.reference.max(axis=0) - lo, 1e-9)
        tx = np.clip((self.reference[:, 0] - lo[0]) / span[0] * (nx - 1), 0.0, nx - 1 - 1e-9)
        ty = np.clip((self.reference[:, 1] - lo[1]) / span[1] * (ny - 1), 0.0, ny - 1 - 1e-9)
        ix, iy = tx.astype(np.intp), ty.astype(np.intp)
        fx, fy = tx - ix, ty - iy
        # Each point's four nodes and bilinear weights, (points, 4).
        nodes: IntArray = np.stack(
            [iy * nx + ix, iy * nx + ix + 1, (iy + 1) * nx + ix, (iy + 1) * nx + ix + 1], axis=1
        )
        weights: FloatArray = np.stack(
            [(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1
        )
        n_points = len(self.reference)
        # The (points x nodes) interpolation matrix and its transpose, dense: four non-zeros a
        # row, but at 1000 x 64 BLAS multiplies it in half the time of a sparse product's call.
        self._interpolate: FloatArray = np.zeros((n_points, self.n_nodes))
        np.put_along_axis(self._interpolate, nodes, weights, axis=1)
        self._spread: FloatArray = np.ascontiguousarray(self._interpolate.T)
        # The 16 node pairs per point (flattened index into the normal matrix) and products.
        self._pairs: IntArray = (
            nodes[:, :, np.newaxis] * self.n_nodes + nodes[:, np.newaxis, :]
        ).reshape(n_points, 16)
        self._pair_weights: FloatArray = (
            weights[:, :, np.newaxis] * weights[:, np.newaxis, :]
        ).reshape(n_points, 16)
        self._penalty = config.smoothness * _difference_gram(nx, ny) + _TIKHONOV * np.eye(
            self.n_nodes
        )
        # The kept healthy set and its normal matrix; with no point healthy that is the penalty.
        self._healthy: BoolArray = np.zeros(n_points, dtype=bool)
        self._healthy_lhs: FloatArray = self._penalty.copy()

    @property
    def n_features(self) -> int:
        return 2 * self.n_nodes

    def features(self, points: FloatArray, healthy: BoolArray) -> FloatArray:
        """(2 * nodes,) node displacements, x then y per node, from (points, 2) positions."""
        return self.fit(points, healthy).nodes.ravel()

    def cleaned(self, points: FloatArray, healthy: BoolArray) -> FloatArray:
        """The points with each one's departure from the field clipped at the Huber limit.

        A point that agrees with its neighbours keeps its position (and its local detail); one
        that has slid off its tissue is pulled back to the limit's distance from the field.
        """
        fit = self.fit(points, healthy)
        shrink = np.minimum(1.0, fit.limit / np.maximum(fit.distance, 1e-12))
        return points - fit.residual * (1.0 - shrink)[:, np.newaxis]

    def at_points(self, nodes: FloatArray) -> FloatArray:
        """(points, 2): the field given by (nodes, 2) values, at the reference points."""
        return self._interpolate @ nodes

    def fit(self, points: FloatArray, healthy: BoolArray) -> FieldFit:
        """The robust fit of one frame (see the module docstring)."""
        displacement = np.asarray(points, dtype=np.float64) - self.reference
        weight = healthy.astype(np.float64)
        n_healthy = int(np.count_nonzero(healthy))
        if self.relative and n_healthy:
            displacement = displacement - (weight @ displacement) / n_healthy
        healthy_lhs = self._healthy_matrix(healthy)
        nodes = self._solve(displacement, weight, healthy_lhs)
        limit = np.inf
        for iteration in range(self.config.robust_iterations + 1):
            residual = displacement - self.at_points(nodes)
            distance = np.sqrt(np.einsum("ij,ij->i", residual, residual))
            if iteration == self.config.robust_iterations or not n_healthy:
                break
            scale = 1.4826 * _median(distance[healthy]) + 1e-6
            limit = self.config.huber_k * scale
            # Huber weights: 1 within the limit, limit / distance beyond it. Only the points
            # beyond it (about a tenth) change the normal matrix, so take their share off the
            # healthy points' matrix instead of assembling it again from every point.
            far = np.flatnonzero(healthy & (distance > limit))
            weight = healthy.astype(np.float64)
            weight[far] = limit / distance[far]
            lhs = healthy_lhs - self._gram(far, 1.0 - weight[far])
            nodes = self._solve(displacement, weight, lhs)
        return FieldFit(nodes, residual, distance, limit)

    def _solve(self, displacement: FloatArray, weight: FloatArray, lhs: FloatArray) -> FloatArray:
        """Weighted penalised least squares: (nodes, 2) displacements."""
        rhs = self._spread @ (displacement * weight[:, np.newaxis])
        # LAPACK's Cholesky solve directly: the matrix is positive definite (the penalty sees
        # to it), and at 64 x 64 numpy.linalg.solve's overhead costs more than the solve.
        _, solved, info = lapack.dposv(lhs, rhs)
        if info != 0:
            raise np.linalg.LinAlgError(f"field normal equations not positive definite ({info})")
        # LAPACK hands back Fortran order; `at_points` multiplies C-ordered nodes in a third of
        # the time (8 instead of 25 us at 900 x 64), and it runs three times a frame.
        return np.ascontiguousarray(solved, dtype=np.float64)

    def _gram(self, points: IntArray, weight: FloatArray) -> FloatArray:
        """sum over `points` of weight * a a^T, a a point's interpolation row (nodes x nodes)."""
        n = self.n_nodes
        products = self._pair_weights[points] * weight[:, np.newaxis]
        gram = np.bincount(self._pairs[points].ravel(), products.ravel(), n * n)
        return np.asarray(gram.reshape(n, n), dtype=np.float64)

    def _healthy_matrix(self, healthy: BoolArray) -> FloatArray:
        """The first fit's normal matrix, kept while the set of healthy points stays the same."""
        if not np.array_equal(healthy, self._healthy):
            # In place: this happens whenever a point is lost or re-found, all run long.
            np.copyto(self._healthy, healthy)
            every = np.flatnonzero(healthy)
            np.add(self._penalty, self._gram(every, np.ones(len(every))), out=self._healthy_lhs)
        return self._healthy_lhs


def _median(values: FloatArray) -> float:
    """np.median of a 1-D array, by partition alone (np.median's generality costs more here)."""
    half = len(values) // 2
    if len(values) % 2:
        return float(np.partition(values, half)[half])
    lower, upper = np.partition(values, (half - 1, half))[half - 1 : half + 1]
    return 0.5 * float(lower + upper)


def _difference_gram(nx: int, ny: int) -> FloatArray:
    """D^T D for the first differences between horizontally and vertically adjacent nodes."""
    n = nx * ny
    gram = np.zeros((n, n))
    index = np.arange(n).reshape(ny, nx)
    for a, b in (
        (index[:, :-1].ravel(), index[:, 1:].ravel()),
        (index[:-1, :].ravel(), index[1:, :].ravel()),
    ):
        np.add.at(gram, (a, a), 1.0)
        np.add.at(gram, (b, b), 1.0)
        np.add.at(gram, (a, b), -1.0)
        np.add.at(gram, (b, a), -1.0)
    return gram
