"""The phantom's tissue at rest: its anatomy and its speckle, as textures made on demand.

`phantom.py` warps these textures into frames; this module only makes them. The anatomy is
echogenicity in dB: layers drawn from the seed (`Layout`), pennate fascicles, bone and its
shadow, blurred by the PSF (`AnatomyBuilder`, one texture per elevational slice). The speckle is
the log of fully developed speckle from a Gaussian PSF, along a chain of partially correlated
patterns (`SpeckleChain`). Both are stored as uint8 grey levels with an offset, so that adding
them is log compression's "echogenicity times speckle" (ANATOMY_OFFSET, SPECKLE_OFFSET).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.fft
from numpy.typing import NDArray

if TYPE_CHECKING:
    from .phantom import PhantomConfig

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

# Grey-level layout of the stored textures: anatomy + speckle - (the sum of both offsets) is
# the image. The offsets let both parts be negative (shadow, speckle nulls) in uint8 storage.
ANATOMY_OFFSET = 40
SPECKLE_OFFSET = 100
# Speckle chain: adjacent patterns have complex correlation exp(-1/STEPS_PER_CORR_LENGTH), so a
# linear blend between neighbours barely lowers the speckle contrast.
STEPS_PER_CORR_LENGTH = 6
# Intensity blur of the displayed speckle, as a fraction of the PSF's sigmas.
_DISPLAY_SMOOTHING = 0.5


@dataclass(frozen=True)
class Layout:
    """The anatomy of one simulated forearm, drawn from the seed (depths in mm, angles in deg).

    Layer depths undulate along the muscle with the texture's period, so geometry, deformation
    and texture all repeat together and stay consistent under probe slip.
    """

    period_mm: float
    superficial_mm: float
    superficial_wave: tuple[float, float, float, float]  # amp1, phase1, amp2, phase2
    deep_mm: float
    deep_wave: tuple[float, float, float, float]
    bone_mm: float
    bone_wave: tuple[float, float, float, float]
    pennation_deg: float
    deep_pennation_deg: float
    bulge_x_mm: float
    bulge_depth_frac: float
    shift_phase: float
    thick_phase: float

    @staticmethod
    def draw(rng: np.random.Generator, period_mm: float, view_mm: float) -> Layout:
        def wave(amp: float) -> tuple[float, float, float, float]:
            phases = rng.uniform(0.0, 2.0 * math.pi, 2)
            return (amp, float(phases[0]), 0.4 * amp, float(phases[1]))

        superficial = float(rng.uniform(3.8, 5.0))
        deep = superficial + float(rng.uniform(10.0, 12.5))
        return Layout(
            period_mm=period_mm,
            superficial_mm=superficial,
            superficial_wave=wave(0.3),
            deep_mm=deep,
            deep_wave=wave(0.9),
            bone_mm=deep + float(rng.uniform(10.0, 13.0)),
            bone_wave=wave(1.5),
            pennation_deg=float(rng.uniform(11.0, 16.0)),
            deep_pennation_deg=float(rng.uniform(16.0, 24.0)),
            bulge_x_mm=float(rng.uniform(0.3, 0.7)) * view_mm,
            bulge_depth_frac=float(rng.uniform(0.4, 0.7)),
            shift_phase=float(rng.uniform(0.0, 2.0 * math.pi)),
            thick_phase=float(rng.uniform(0.0, 2.0 * math.pi)),
        )

    def _depth(self, mean: float, wave: tuple[float, float, float, float], x_mm: F64) -> F64:
        k = 2.0 * math.pi / self.period_mm
        a1, p1, a2, p2 = wave
        result: F64 = mean + a1 * np.sin(k * x_mm + p1) + a2 * np.sin(2.0 * k * x_mm + p2)
        return result

    def superficial(self, x_mm: F64) -> F64:
        """Depth of the superficial aponeurosis at tissue position x."""
        return self._depth(self.superficial_mm, self.superficial_wave, x_mm)

    def deep(self, x_mm: F64) -> F64:
        """Depth of the deep aponeurosis."""
        return self._depth(self.deep_mm, self.deep_wave, x_mm)

    def bone(self, x_mm: F64) -> F64:
        """Depth of the bone surface (radius)."""
        return self._depth(self.bone_mm, self.bone_wave, x_mm)


class AnatomyBuilder:
    """Echogenicity of the rest tissue (grey levels), for any elevational slice.

    Everything that does not depend on the elevation is computed once; a slice then only moves
    and re-weights the fascicles and their gaps, which is what sliding the imaging plane through
    a pennate muscle looks like.
    """

    def __init__(
        self,
        cfg: PhantomConfig,
        lay: Layout,
        shape: tuple[int, int],
        margin_y: int,
        seed: np.random.SeedSequence,
    ) -> None:
        """`shape`: (rows, columns) of the textures; row `margin_y` is the skin surface."""
        rng = np.random.default_rng(seed)
        self._cfg = cfg
        mm = cfg.mm_per_px
        rows, cols = shape
        x = (np.arange(cols, dtype=np.float64) * mm)[np.newaxis, :]
        d = ((np.arange(rows, dtype=np.float64) - margin_y) * mm)[:, np.newaxis]
        top, deep, bone = lay.superficial(x), lay.deep(x), lay.bone(x)
        ones = np.ones_like(top)

        level = piecewise(
            d,
            [0.15 * ones, 0.9 * ones, top - 0.2, top + 0.2, bone + 0.3, bone + 0.8],
            [-20.0, -9.0, -9.0, -3.0, -3.0, -28.0],
        )
        level = level + 1.5 * _smooth_noise(rng, (rows, cols), 2.5 / mm)  # echo variation
        features = 28.0 * _line(d, 0.3, 0.1) + 8.0 * _line(d, 0.7, 0.25)  # skin, dermis
        for depth in rng.uniform(1.2, lay.superficial_mm - 0.6, 3):
            phase = float(rng.uniform(0.0, 2.0 * math.pi))
            wave = depth + 0.15 * np.sin(6.0 * math.pi * x / lay.period_mm + phase)
            features = features + 14.0 * _line(d, wave, 0.07)  # septa in the fat
        features = features + 40.0 * _line(d, top, 0.22) + 20.0 * _line(d, top + 0.45, 0.12)
        features = features + 40.0 * _line(d, deep, 0.25) + 18.0 * _line(d, deep - 0.4, 0.12)
        features = features + 44.0 * _line(d, bone, 0.2)
        self._shadow = 1.0 / (1.0 + np.exp(-(d - bone - 0.4) / 0.15))
        self._base = level + features

        # Fascicle coordinates: constant along each fascicle (intercept with the aponeurosis).
        pen = math.radians(lay.pennation_deg)
        self._q_main = x - (d - top) / math.tan(pen) - 0.02 * (d - top) ** 2
        self._mask_main = _band(d, top + 0.25, deep - 0.25, 0.15)
        pen2 = math.radians(lay.deep_pennation_deg)
        self._q_deep = x + (d - deep) / math.tan(pen2)
        self._mask_deep = _band(d, deep + 0.3, bone - 0.3, 0.15)
        self._fascicles_main = _Fascicles(rng, lay.period_mm, pen, (16.0, 26.0))
        self._fascicles_deep = _Fascicles(rng, lay.period_mm, pen2, (12.0, 20.0))
        # Gaps along the fascicles, two independent fields rotated by elevation.
        self._gaps = tuple(_smooth_noise(rng, (rows, cols), 1.2 / mm) for _ in range(2))

        psf = (cfg.psf_lateral_mm / mm / math.sqrt(2.0), cfg.psf_axial_mm / mm / math.sqrt(2.0))
        self._intensity_blur = _gaussian_transfer((rows, cols), psf, real=True)

    def slice(self, elevation_mm: float) -> U8:
        """Anatomy grey levels (offset by ANATOMY_OFFSET) of the slice at this elevation."""
        cfg = self._cfg
        # Rotating between two independent fields keeps the statistics; 1 mm is one radian.
        turn = elevation_mm / 1.0
        gaps = math.cos(turn) * self._gaps[0] + math.sin(turn) * self._gaps[1]
        present = 1.0 / (1.0 + np.exp(-(2.0 * gaps + 0.8)))
        main = self._fascicles_main.profile(self._q_main, elevation_mm) * self._mask_main
        deep = self._fascicles_deep.profile(self._q_deep, elevation_mm) * self._mask_deep
        db = self._base + present * (main + deep)
        db = np.minimum(db, 42.0) * (1.0 - self._shadow) + self._shadow * np.minimum(db, -28.0)
        spectrum = scipy.fft.rfft2(10.0 ** (db / 10.0)) * self._intensity_blur
        power = np.asarray(scipy.fft.irfft2(spectrum, s=db.shape), dtype=np.float64)
        db = 10.0 * np.log10(np.maximum(power, 1e-4))
        grey = (255.0 / cfg.dynamic_range_db) * (db + cfg.gain_db) + ANATOMY_OFFSET
        return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


class _Fascicles:
    """A set of fascicles as bright lines, described by their intercepts along the muscle."""

    def __init__(
        self,
        rng: np.random.Generator,
        period_mm: float,
        pennation_rad: float,
        brightness_db: tuple[float, float],
    ) -> None:
        sin_pen = math.sin(pennation_rad)
        positions = []
        q = 0.0
        while True:
            q += float(rng.uniform(0.35, 0.9)) / sin_pen  # perpendicular spacing 0.35-0.9 mm
            if q >= period_mm:
                break
            positions.append(q)
        n = len(positions)
        self._q = np.asarray(positions)
        self._width = rng.uniform(0.08, 0.2, n) / sin_pen
        self._brightness = rng.uniform(*brightness_db, n)
        self._elevation = rng.uniform(-2.0, 2.0, n)  # where across the muscle each is brightest
        self._drift = rng.normal(0.0, 0.4, n)  # fascicles run slightly obliquely to the plane
        self._period = period_mm
        self._grid = np.linspace(0.0, period_mm, 4096, endpoint=False)

    def profile(self, q: F64, elevation_mm: float) -> F64:
        """Brightness (dB) at fascicle coordinates q for the slice at this elevation."""
        line = np.zeros_like(self._grid)
        half = 0.5 * self._period
        for q0, width, bright, elev, drift in zip(
            self._q, self._width, self._brightness, self._elevation, self._drift, strict=True
        ):
            centre = q0 + drift * elevation_mm
            dist = (self._grid - centre + half) % self._period - half
            seen = 0.35 + 0.65 * math.exp(-((elevation_mm - elev) ** 2) / (2.0 * 0.7**2))
            line += bright * seen * np.exp(-(dist**2) / (2.0 * width**2))
        result: F64 = np.interp(q, self._grid, line, period=self._period)
        return result


class TextureBank:
    """Textures by index, made on first use and then kept.

    The lock keeps a phantom shared between threads (a probe simulator and a bulk renderer)
    deterministic: each texture is made once, by one thread, from its own random stream.
    """

    _lock = threading.Lock()  # one for all banks: the speckle chain behind them is shared

    def __init__(self, size: int, make: Callable[[int], U8]) -> None:
        self._make = make
        self._items: list[U8 | None] = [None] * size

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> U8:
        item = self._items[index]
        if item is None:
            with self._lock:
                item = self._items[index]
                if item is None:
                    item = self._make(index)
                    self._items[index] = item
        return item


class SpeckleChain:
    """Log-compressed speckle patterns in which neighbours correlate exp(-1/steps).

    An AR(1) walk of white complex scatterer fields, run in the frequency domain (white noise is
    white there too, and only the bins the PSF passes need drawing), each state filtered by the
    PSF. It runs outwards from the centre state in both directions with separate random streams
    (AR(1) is reversible), so any state can be made on demand and is the same whenever it is.
    """

    def __init__(
        self,
        cfg: PhantomConfig,
        shape: tuple[int, int],
        seed: np.random.SeedSequence,
        n: int,
        centre: int,
    ) -> None:
        """`n` states of `shape` (rows, columns), walked outwards from state `centre`."""
        self._shape = shape
        sigma = (cfg.psf_lateral_mm / cfg.mm_per_px, cfg.psf_axial_mm / cfg.mm_per_px)
        transfer = _gaussian_transfer(self._shape, sigma, real=False)
        self._band = transfer > 1e-4 * float(transfer.max())
        # Scanners smooth the detected image (compounding, speckle reduction, scan conversion):
        # a slight blur of the intensity fills the point-like nulls that log compression would
        # otherwise turn into a black network.
        smooth = (_DISPLAY_SMOOTHING * sigma[0], _DISPLAY_SMOOTHING * sigma[1])
        self._display = _gaussian_transfer(self._shape, smooth, real=True).astype(np.float32)
        # Unit mean intensity: with unit-variance bins and an orthonormal FFT, E|Z|^2 = mean(H^2).
        gain = 1.0 / math.sqrt(float(np.mean(transfer**2)))
        self._transfer = (transfer[self._band] * gain).astype(np.float32)
        self._rho = math.exp(-1.0 / STEPS_PER_CORR_LENGTH)
        self._grey_per_db = 255.0 / cfg.dynamic_range_db * cfg.speckle_contrast
        self._n = n
        self._centre = centre
        centre_seed, up_seed, down_seed = seed.spawn(3)
        # Spectra of every state walked so far (band bins only), and a generator per direction.
        self._spectra = {centre: self._white(np.random.default_rng(centre_seed))}
        self._rngs = {1: np.random.default_rng(up_seed), -1: np.random.default_rng(down_seed)}

    def _white(self, rng: np.random.Generator) -> NDArray[np.complex64]:
        count = int(np.count_nonzero(self._band))
        pair = rng.standard_normal((2, count), dtype=np.float32) * np.float32(math.sqrt(0.5))
        result: NDArray[np.complex64] = pair[0] + 1j * pair[1]
        return result

    def state(self, j: int) -> U8:
        """Speckle grey levels (offset by SPECKLE_OFFSET) of chain state j."""
        if not 0 <= j < self._n:
            raise IndexError(j)
        step = 1 if j >= self._centre else -1
        innovation = math.sqrt(1.0 - self._rho**2)
        index = self._centre
        while index != j:
            if index + step not in self._spectra:
                fresh = innovation * self._white(self._rngs[step])
                self._spectra[index + step] = self._rho * self._spectra[index] + fresh
            index += step
        full = np.zeros(self._shape, dtype=np.complex64)
        full[self._band] = self._spectra[j] * self._transfer
        field = np.asarray(scipy.fft.ifft2(full, norm="ortho", workers=-1), dtype=np.complex64)
        power = np.asarray(field.real**2 + field.imag**2, dtype=np.float32)
        power = np.asarray(
            scipy.fft.irfft2(scipy.fft.rfft2(power, workers=-1) * self._display, s=self._shape),
            dtype=np.float32,
        )
        grey = self._grey_per_db * 10.0 * np.log10(np.maximum(power, 1e-6)) + SPECKLE_OFFSET
        return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def _gaussian_transfer(shape: tuple[int, int], sigma_xy: tuple[float, float], real: bool) -> F64:
    """FFT of a unit-sum Gaussian with sigmas (x, y) in px, for rfft2 (real) or fft2 layout."""
    fy = np.fft.fftfreq(shape[0])[:, np.newaxis]
    fx = (np.fft.rfftfreq(shape[1]) if real else np.fft.fftfreq(shape[1]))[np.newaxis, :]
    sx, sy = sigma_xy
    result: F64 = np.exp(-2.0 * math.pi**2 * ((sx * fx) ** 2 + (sy * fy) ** 2))
    return result


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> F64:
    """Periodic low-pass Gaussian noise with unit standard deviation."""
    white = rng.standard_normal(shape)
    smooth = scipy.fft.irfft2(
        scipy.fft.rfft2(white) * _gaussian_transfer(shape, (sigma_px, sigma_px), real=True),
        s=shape,
    )
    result: F64 = smooth / float(np.std(smooth))
    return result


def piecewise(d: F64, knots: list[F64], values: list[float]) -> F64:
    """Piecewise-linear profile in depth d with per-column knots (increasing), flat outside."""
    result = np.full(np.broadcast_shapes(d.shape, knots[0].shape), values[0])
    for i in range(len(knots) - 1):
        span = np.maximum(knots[i + 1] - knots[i], 1e-6)
        result += (values[i + 1] - values[i]) * np.clip((d - knots[i]) / span, 0.0, 1.0)
    return result


def _line(d: F64, centre: F64 | float, sigma: float) -> F64:
    result: F64 = np.exp(-((d - centre) ** 2) / (2.0 * sigma**2))
    return result


def _band(d: F64, start: F64, stop: F64, soft: float) -> F64:
    """Smooth indicator of start < d < stop."""
    rise = 1.0 / (1.0 + np.exp(-(d - start) / soft))
    fall = 1.0 / (1.0 + np.exp((d - stop) / soft))
    result: F64 = rise * fall
    return result
