"""A B-mode phantom: a longitudinal view of a forearm extensor that deforms with the wrist angle.

What it is for: tracking and regression code needs images whose point motion relates to the
angle the way real muscle does (smoothly, a little nonlinearly, differently in different regions)
and that fight the tracker the way real scans do. It is not an acoustic simulation.

How it is built (all the expensive work happens once, in `__init__`):

- Tissue at rest is a fixed texture in "tissue pixels", periodic along the muscle so that probe
  slip never runs off its edge. Its grey level is log-compressed echo, so it is the sum of an
  anatomy part (echogenicity in dB: skin, dark subcutaneous fat with septa, superficial and deep
  aponeuroses, pennate fascicles, a deeper muscle, bone with its shadow) and a speckle part (the
  log of fully developed, Rayleigh-distributed speckle from a Gaussian point spread function).
  Adding them is exactly what log compression does to "echogenicity times speckle". Those
  textures are made in `phantom_tissue.py`; this module warps and blends them into frames.
- A frame is that texture warped by `cv2.remap` with a smooth displacement field evaluated on a
  coarse grid (a function of the angle, plus slip) and upsampled bilinearly, then an output-domain
  field (depth attenuation plus electronic noise) is added.
- Effects that make tracking hard blend between precomputed textures instead of generating
  anything per frame: out-of-plane motion moves along a bank of elevational slices (anatomy and
  speckle both change, reversibly with the angle); speckle decorrelation moves along a chain of
  partially correlated speckle patterns with session time and deformation (irreversible in time).
  Electronic noise picks a shifted window of a small bank of noise fields by a hash of the time.

So `render(angle_deg, t_s)` is a pure function of its arguments, and costs about one remap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .phantom_tissue import (
    ANATOMY_OFFSET,
    SPECKLE_OFFSET,
    STEPS_PER_CORR_LENGTH,
    AnatomyBuilder,
    Layout,
    SpeckleChain,
    TextureBank,
    piecewise,
)

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

# Anatomy + speckle - _COMBINE_OFFSET is the image (phantom_tissue.py stores both with offsets).
_COMBINE_OFFSET = ANATOMY_OFFSET + SPECKLE_OFFSET
_FIELD_OFFSET = 128  # the output-domain field (attenuation + noise) is stored around 128

# Length of the chain that time/deformation decorrelation walks back and forth along.
_DECORRELATION_CHAIN_CORR_LENGTHS = 4
# Elevational spacing of the anatomy slices for out-of-plane motion (mm).
_SLICE_SPACING_MM = 0.15
# Noise bank: this many independent fields, each wider by this many px to pick windows from.
_NOISE_FIELDS = 8
_NOISE_SHIFTS = 64
# Coarse grid of the displacement field: one node per this many output px.
_NODE_SPACING_PX = 16
# The phantom deforms over the physiological range only; beyond it the tissue stays put.
_MAX_ANGLE_DEG = 90.0


@dataclass(frozen=True)
class PhantomConfig:
    """Image geometry, imaging effects and how much the tissue deforms (defaults: effects off).

    Every effect defaults to 0 (off), so a plain config is the clean reference. Use
    `PhantomConfig.realistic()` for the five effects at strengths that look like a real scan
    and still track (the paper's within-trial protocol then gives about 1-1.5 deg RMSE).
    """

    seed: int = 0
    height_px: int = 512
    width_px: int = 512
    mm_per_px: float = 0.08
    # 0 = off; speckle correlation lengths renewed per minute of session time, and again per
    # 60 deg away from neutral (strain also decorrelates speckle).
    speckle_decorrelation: float = 0.0
    # 0 = off; elevational motion of the tissue through the imaging plane at +/-60 deg, mm.
    out_of_plane: float = 0.0
    # 0 = off; slow drift of the probe along the muscle over the skin.
    probe_slip_mm_per_min: float = 0.0
    # 0 = off; additive electronic noise, grey levels (slightly blurred like the image).
    noise_sd: float = 0.0
    # 0 = off; slow muscle activation unrelated to the angle (co-contraction): the belly slides,
    # thickens and rotates as if the wrist were off by this many degrees RMS.
    activation_deg: float = 0.0
    # Longitudinal shift of the muscle belly at +/-60 deg (mm); 3 mm is about 37 px.
    shift_mm: float = 3.0
    # Change of muscle thickness at +60 deg (mm); thinning in flexion is smaller.
    thickening_mm: float = 1.0
    # Rotation of the fascicles (change of pennation angle) at +/-60 deg.
    pennation_change_deg: float = 1.0
    # 0 = every motion linear in the angle; 1 = saturating, asymmetric and quadratic motions.
    nonlinearity: float = 0.5
    # Gaussian point spread function sigmas, which set the speckle grain (mm).
    psf_lateral_mm: float = 0.28
    psf_axial_mm: float = 0.14
    # Scale of the log-speckle (1 = raw single-look Rayleigh speckle; scanners' compounding and
    # speckle reduction smooth it further; the intensity is already blurred slightly).
    speckle_contrast: float = 1.0
    # Elevational motion (mm) over which speckle decorrelates to 1/e (about half a slice width).
    elevational_corr_mm: float = 0.5
    # Log compression: this many dB span the 255 grey levels.
    dynamic_range_db: float = 60.0
    # Level of 0 dB tissue above the black level (dB; muscle is -3 dB): overall brightness.
    gain_db: float = 10.0
    # Depth attenuation left over after time-gain compensation (dB per cm of depth).
    attenuation_db_per_cm: float = 1.5

    @classmethod
    def realistic(cls, seed: int = 0, **overrides: float | int) -> PhantomConfig:
        """All five effects on at strengths like a real scan: harder to track, still under 2 deg.

        Speckle renews by half a correlation length per minute, the plane moves 0.3 mm through
        the tissue at 60 deg, the probe slips 0.3 mm/min, noise is 4 grey levels and the muscle
        wanders by 1 deg RMS on its own. `overrides` replace any field.
        """
        base = cls(
            seed=seed,
            speckle_decorrelation=0.5,
            out_of_plane=0.3,
            probe_slip_mm_per_min=0.3,
            noise_sd=4.0,
            activation_deg=1.0,
        )
        return replace(base, **overrides)  # type: ignore[arg-type]


class Phantom:
    """Renders B-mode frames of the simulated muscle at a wrist angle and a session time."""

    def __init__(self, config: PhantomConfig = PhantomConfig()) -> None:
        _validate(config)
        self.config = config
        seeds = np.random.SeedSequence([config.seed, 0x5EED]).spawn(6)
        self._height = config.height_px
        self._width = config.width_px
        self._period_px = 2 * config.width_px
        mm = config.mm_per_px
        self._layout = Layout.draw(
            np.random.default_rng(seeds[0]), self._period_px * mm, config.width_px * mm
        )
        self._activation = _SlowSignal(np.random.default_rng(seeds[1]), (0.02, 0.3))
        self._noise_seed = int(seeds[2].generate_state(1)[0])

        self._grid_nodes()
        self._margin_x, self._margin_y = self._margins()
        self._crop_width = self._width + 2 * self._margin_x
        self._tex_height = self._height + 2 * self._margin_y

        fmax = self._max_elevation_factor()
        self._n_slices = 2 * math.ceil(config.out_of_plane * fmax / _SLICE_SPACING_MM) + 1
        self._chain_centre = math.ceil(
            config.out_of_plane * fmax / config.elevational_corr_mm * STEPS_PER_CORR_LENGTH
        )
        self._n_states = 2 * self._chain_centre + 1
        if config.speckle_decorrelation > 0:
            self._n_states += _DECORRELATION_CHAIN_CORR_LENGTHS * STEPS_PER_CORR_LENGTH

        # Textures are made on first use and kept: a session pays only for the speckle states and
        # slices it visits, and a phantom with the effects off makes exactly one texture.
        shape = (self._tex_height, self._period_px)
        anatomy = AnatomyBuilder(config, self._layout, shape, self._margin_y, seeds[3])
        chain = SpeckleChain(config, shape, seeds[4], self._n_states, self._chain_centre)
        self._anatomy: TextureBank | None
        if self._n_slices == 1:
            # No elevational blending: fold the anatomy into each speckle state once.
            rest = anatomy.slice(0.0)
            self._anatomy = None
            self._speckle = TextureBank(
                self._n_states, lambda j: self._extend(_combine(rest, chain.state(j)))
            )
        else:
            self._anatomy = TextureBank(
                self._n_slices, lambda k: self._extend(anatomy.slice(self._slice_elevation_mm(k)))
            )
            self._speckle = TextureBank(self._n_states, lambda j: self._extend(chain.state(j)))
        self._speckle[self._chain_centre]  # the rest texture now, so no first frame is slow
        self._fields = self._output_fields(np.random.default_rng(seeds[5]))

        grid_y, grid_x = np.mgrid[0 : self._height, 0 : self._width].astype(np.float32)
        self._grid_x: F32 = grid_x
        self._grid_y: F32 = grid_y

    # ----------------------------------------------------------------------------- public API

    def render(self, angle_deg: float, t_s: float) -> U8:
        """One frame (uint8, height x width) at wrist angle `angle_deg` and session time `t_s`."""
        a = _normalised_angle(angle_deg)
        slip_px = self._slip_px(t_s)
        off_x, off_y = self._source_offsets(a, t_s)
        x0 = math.floor(slip_px) - self._margin_x
        texture = self._texture(a, t_s, x0 % self._period_px)
        size = (self._width, self._height)
        map_x = cv2.resize((off_x - x0).astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
        map_y = cv2.resize(
            (off_y + self._margin_y).astype(np.float32), size, interpolation=cv2.INTER_LINEAR
        )
        np.add(map_x, self._grid_x, out=map_x)
        np.add(map_y, self._grid_y, out=map_y)
        warped = _u8(
            cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        )
        return _u8(cv2.addWeighted(warped, 1.0, self._field(t_s), 1.0, -float(_FIELD_OFFSET)))

    def tissue_xy(self, points_xy: ArrayLike, angle_deg: float, t_s: float) -> F64:
        """Where the tissue seen at image points (x, y px) sits at rest, in tissue px.

        The ground truth for tracking: a tracker that follows tissue keeps this constant. It
        includes slip (tissue x keeps growing as the probe slides) and matches `render` exactly,
        because both interpolate the same coarse displacement grid the same way.
        """
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        off_x, off_y = self._source_offsets(_normalised_angle(angle_deg), t_s)
        x, y = pts[:, 0], pts[:, 1]
        out = np.empty_like(pts)
        out[:, 0] = x + self._interpolate(off_x, x, y)
        out[:, 1] = y + self._interpolate(off_y, x, y)
        return out

    def prepare(self) -> None:
        """Make every texture now (not on first use), e.g. before a real-time simulated probe.

        `PhantomConfig.realistic()` at 512x512 has 35 speckle states and 7 anatomy slices: a few
        seconds in all (50-100 ms each on a loaded 2-core machine). Without this, each texture
        is made by the first frame that needs it, which then takes that much longer.
        """
        banks = [self._speckle] if self._anatomy is None else [self._speckle, self._anatomy]
        for bank in banks:
            for index in range(len(bank)):
                bank[index]

    def elevation_mm(self, angle_deg: float) -> float:
        """Elevational offset of the imaging plane in the tissue (mm), from out-of-plane motion."""
        a = _normalised_angle(angle_deg)
        return self.config.out_of_plane * self._shape_shift(a)

    # ------------------------------------------------------------------------ deformation model

    def _grid_nodes(self) -> None:
        """Coarse nodes placed where `cv2.resize` (INTER_LINEAR) puts the source pixel centres."""
        nx = max(2, round(self._width / _NODE_SPACING_PX))
        ny = max(2, round(self._height / _NODE_SPACING_PX))
        self._node_x: F64 = (np.arange(nx) + 0.5) * self._width / nx - 0.5
        self._node_y: F64 = (np.arange(ny) + 0.5) * self._height / ny - 0.5

    def _shape_shift(self, a: float) -> float:
        """Longitudinal shift versus normalised angle: linear blended with a saturating curve."""
        n = self.config.nonlinearity
        return (1.0 - n) * a + n * math.tanh(1.5 * a) / math.tanh(1.5)

    def _shape_thick(self, a: float) -> float:
        """Thickening versus angle: asymmetric (extension thickens more than flexion thins)."""
        n = self.config.nonlinearity
        return (1.0 - n) * a + n * (math.exp(1.2 * a) - 1.0) / (math.exp(1.2) - 1.0)

    def _max_elevation_factor(self) -> float:
        a = _MAX_ANGLE_DEG / 60.0
        return max(abs(self._shape_shift(a)), abs(self._shape_shift(-a)))

    def _slip_px(self, t_s: float) -> float:
        cfg = self.config
        return cfg.probe_slip_mm_per_min * (t_s / 60.0) / cfg.mm_per_px

    def _source_offsets(self, a: float, t_s: float) -> tuple[F64, F64]:
        """Per coarse node: tissue position minus image position (px), for angle a = deg/60."""
        activation = self.config.activation_deg / 60.0 * self._activation(t_s)
        return self._offsets(a, self._slip_px(t_s), activation)

    def _offsets(self, a: float, slip_px: float, activation: float) -> tuple[F64, F64]:
        """The displacement model: `_source_offsets` with slip and activation (in a's units).

        Built in mm from depth profiles that follow the layers at the node's tissue position:
        the muscle belly slides (most at mid-depth, skin hardly, the deeper muscle the other
        way), the muscle thickens against the fixed bone, the fascicles rotate (a shear that is
        zero at the aponeuroses' mean), and one region bulges on its own.
        """
        cfg = self.config
        lay = self._layout
        mm = cfg.mm_per_px
        x_mm = (self._node_x + slip_px) * mm
        d = (self._node_y * mm)[:, np.newaxis]
        top, deep, bone = lay.superficial(x_mm), lay.deep(x_mm), lay.bone(x_mm)
        thick = deep - top
        k = 2.0 * math.pi / lay.period_mm

        skin = np.full_like(top, 0.5)
        knots = [skin, top, top + 0.5 * thick, deep, deep + 0.4 * (bone - deep), bone]
        slide = piecewise(d, knots, [0.0, 0.45, 1.0, 0.7, -0.3, 0.0])
        stretch = 1.0 + 0.25 * np.sin(k * x_mm + lay.shift_phase)
        # Activation deforms the muscle as a change of angle would, except the bulge and the
        # out-of-plane motion, which follow the joint itself.
        muscle = a + activation
        dx = cfg.shift_mm * self._shape_shift(muscle) * slide * stretch

        pennation = math.radians(lay.pennation_deg)
        rotated = pennation + math.radians(cfg.pennation_change_deg) * muscle
        shear_per_mm = 1.0 / math.tan(rotated) - 1.0 / math.tan(pennation)
        shear = piecewise(d, [skin, top, deep, bone], [0.0, 1.0, -1.0, 0.0])
        dx = dx - shear_per_mm * 0.5 * thick * shear

        swell = piecewise(d, [top, deep, bone], [0.0, 1.0, 0.0])
        amount = cfg.thickening_mm * self._shape_thick(muscle)
        dy = amount * swell * (1.0 + 0.3 * np.sin(k * x_mm + lay.thick_phase))

        n = cfg.nonlinearity
        if n > 0:
            bx = (x_mm - lay.bulge_x_mm + 0.5 * lay.period_mm) % lay.period_mm
            bx -= 0.5 * lay.period_mm
            by = d - (top + lay.bulge_depth_frac * thick)
            blob = np.exp(-(bx**2 + by**2) / (2.0 * 3.0**2))
            dx = dx + 0.8 * n * a * abs(a) * blob
            dy = dy + 0.5 * n * a * a * blob

        return slip_px - dx / mm, -dy / mm

    def _margins(self) -> tuple[int, int]:
        """Texture margins (px) that no displacement can exceed, so remap never reads a border."""
        max_x = max_y = 0.0
        bound = self._activation.bound * self.config.activation_deg / 60.0
        a_max = _MAX_ANGLE_DEG / 60.0
        # The bound over a grid of angles, of positions along the (periodic) muscle and of
        # activation extremes, plus a few px for what the grid misses between its points.
        for a in np.linspace(-a_max, a_max, 25):
            for slip_px in np.linspace(0.0, self._period_px, 7)[:-1]:
                for activation in (-bound, 0.0, bound):
                    ox, oy = self._offsets(float(a), float(slip_px), activation)
                    max_x = max(max_x, float(np.max(np.abs(ox - slip_px))))
                    max_y = max(max_y, float(np.max(np.abs(oy))))
        return math.ceil(max_x) + 4, math.ceil(max_y) + 4

    def _interpolate(self, coarse: F64, x: F64, y: F64) -> F64:
        """Bilinear interpolation of a node grid exactly as `cv2.resize` does it (edges clamp)."""
        ny, nx = coarse.shape
        sx = np.clip((x + 0.5) * nx / self._width - 0.5, 0.0, nx - 1.0)
        sy = np.clip((y + 0.5) * ny / self._height - 0.5, 0.0, ny - 1.0)
        ix = np.minimum(np.floor(sx).astype(np.intp), nx - 2)
        iy = np.minimum(np.floor(sy).astype(np.intp), ny - 2)
        fx, fy = sx - ix, sy - iy
        top = coarse[iy, ix] * (1.0 - fx) + coarse[iy, ix + 1] * fx
        bottom = coarse[iy + 1, ix] * (1.0 - fx) + coarse[iy + 1, ix + 1] * fx
        result: F64 = top * (1.0 - fy) + bottom * fy
        return result

    # ------------------------------------------------------------------- textures and blending

    def _slice_elevation_mm(self, k: int) -> float:
        return (k - self._n_slices // 2) * _SLICE_SPACING_MM

    def _extend(self, texture: U8) -> U8:
        """Append the first crop-width columns, so every crop of the periodic texture is a view."""
        return np.ascontiguousarray(np.concatenate([texture, texture[:, : self._crop_width]], 1))

    def _texture(self, a: float, t_s: float, x0: int) -> U8:
        """The rest texture for this frame, cropped to the columns the warp reads."""
        cfg = self.config
        cols = slice(x0, x0 + self._crop_width)
        elevation = cfg.out_of_plane * self._shape_shift(a)
        # Position along the speckle chain, in steps: elevation, then renewal with time and strain.
        position = self._chain_centre + elevation / cfg.elevational_corr_mm * STEPS_PER_CORR_LENGTH
        if cfg.speckle_decorrelation > 0:
            renewal = cfg.speckle_decorrelation * (t_s / 60.0 + abs(a))
            position += renewal * STEPS_PER_CORR_LENGTH
        speckle = _blend(self._speckle, _reflect(position, self._n_states), cols)
        if self._anatomy is None:
            return speckle
        slice_pos = elevation / _SLICE_SPACING_MM + self._n_slices // 2
        anatomy = _blend(self._anatomy, min(max(slice_pos, 0.0), self._n_slices - 1.0), cols)
        return _combine(anatomy, speckle)

    def _output_fields(self, rng: np.random.Generator) -> list[U8]:
        """Depth attenuation plus electronic noise, fixed to the probe (not to the tissue)."""
        cfg = self.config
        grey_per_db = 255.0 / cfg.dynamic_range_db
        depth_cm = np.arange(self._height, dtype=np.float64) * cfg.mm_per_px / 10.0
        attenuation = -grey_per_db * cfg.attenuation_db_per_cm * depth_cm
        if cfg.noise_sd <= 0:
            field = _FIELD_OFFSET + np.repeat(attenuation[:, np.newaxis], self._width, axis=1)
            return [np.clip(np.rint(field), 0, 255).astype(np.uint8)]
        fields = []
        shape = (self._height, self._width + _NOISE_SHIFTS)
        for _ in range(_NOISE_FIELDS):
            white = rng.standard_normal(shape, dtype=np.float32)
            noise = np.asarray(cv2.GaussianBlur(white, (0, 0), 0.6), dtype=np.float32)
            noise = noise * np.float32(cfg.noise_sd / float(np.std(noise)))
            field = _FIELD_OFFSET + attenuation[:, np.newaxis] + noise
            fields.append(np.clip(np.rint(field), 0, 255).astype(np.uint8))
        return fields

    def _field(self, t_s: float) -> U8:
        """The output-domain field for this time: a noise window chosen by a hash of `t_s`."""
        if len(self._fields) == 1:
            return self._fields[0]
        micros = round(t_s * 1e6) & 0xFFFFFFFFFFFFFFFF
        h = int(np.random.SeedSequence([self._noise_seed, micros]).generate_state(1)[0])
        field = self._fields[h % _NOISE_FIELDS]
        shift = (h // _NOISE_FIELDS) % _NOISE_SHIFTS
        return field[:, shift : shift + self._width]


class _SlowSignal:
    """A seeded sum of slow sinusoids with unit RMS: deterministic at any time."""

    def __init__(self, rng: np.random.Generator, band_hz: tuple[float, float], n: int = 12) -> None:
        self._freq = rng.uniform(band_hz[0], band_hz[1], n)
        self._phase = rng.uniform(0.0, 2.0 * math.pi, n)
        self._amp = np.full(n, math.sqrt(2.0 / n))
        self.bound = float(np.sum(self._amp))

    def __call__(self, t_s: float) -> float:
        phase = 2.0 * math.pi * self._freq * t_s + self._phase
        return float(np.sum(self._amp * np.sin(phase)))


# ---------------------------------------------------------------------------------- helpers


def _combine(anatomy: U8, speckle: U8) -> U8:
    """Anatomy + speckle in grey levels (log compression turns the product into a sum)."""
    return _u8(cv2.addWeighted(anatomy, 1.0, speckle, 1.0, -float(_COMBINE_OFFSET)))


def _blend(textures: TextureBank, position: float, cols: slice) -> U8:
    """Linear blend of the two textures around a fractional position, cropped to `cols`."""
    if len(textures) == 1:
        return textures[0][:, cols]
    j = min(int(position), len(textures) - 2)
    frac = position - j
    if frac <= 0.0:
        return textures[j][:, cols]
    return _u8(cv2.addWeighted(textures[j][:, cols], 1.0 - frac, textures[j + 1][:, cols], frac, 0))


def _reflect(position: float, n: int) -> float:
    """Fold a position onto [0, n - 1] by bouncing at the ends (a chain walked back and forth)."""
    if n <= 1:
        return 0.0
    period = 2.0 * (n - 1)
    r = position % period
    return r if r <= n - 1 else period - r


def _u8(image: object) -> U8:
    """OpenCV's results typed as what they are (no copy: they already are uint8 arrays)."""
    return np.asarray(image, dtype=np.uint8)


def _normalised_angle(angle_deg: float) -> float:
    clipped = min(max(float(angle_deg), -_MAX_ANGLE_DEG), _MAX_ANGLE_DEG)
    return clipped / 60.0


def _validate(cfg: PhantomConfig) -> None:
    """Reject settings that cannot make a sensible image, with a message that says which."""
    if cfg.seed < 0:
        raise ValueError(f"seed must be >= 0 (got {cfg.seed})")
    if cfg.height_px < 32 or cfg.width_px < 32:
        raise ValueError(f"image must be at least 32x32 px (got {cfg.height_px}x{cfg.width_px})")
    for name in (
        "mm_per_px",
        "psf_lateral_mm",
        "psf_axial_mm",
        "elevational_corr_mm",
        "speckle_contrast",
        "dynamic_range_db",
    ):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"{name} must be > 0 (got {getattr(cfg, name)})")
    for name in (
        "speckle_decorrelation",
        "out_of_plane",
        "probe_slip_mm_per_min",
        "noise_sd",
        "activation_deg",
        "shift_mm",
        "thickening_mm",
        "attenuation_db_per_cm",
    ):
        if not getattr(cfg, name) >= 0:
            raise ValueError(f"{name} must be >= 0 (got {getattr(cfg, name)})")
    if not 0.0 <= cfg.nonlinearity <= 1.0:
        raise ValueError(f"nonlinearity must be within [0, 1] (got {cfg.nonlinearity})")
