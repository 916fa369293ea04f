"""Host-side goniometer calibration: zero, gain and 2x2 crosstalk, saved with the sensor serial.

    angle_deg = C @ (gain * (raw - zero))

`zero` is measured at the neutral posture, `gain` (deg per count) and the crosstalk matrix `C`
(unit diagonal) from single-plane moves against a known angle. The twin-axis SG110/A crosstalk
is specified under +/-5 % over +/-60 deg, so C's off-diagonals are small but not negligible at
the wrist. The file is JSON (data, never code) with a version and the sensor serial, so a
calibration is never applied to a different sensor by mistake.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .errors import InputError

FORMAT_VERSION = 1
DEFAULT_DEG_PER_COUNT = 0.01  # nominal adapter scale before calibration (see docs/protocols.md)


def _identity() -> tuple[tuple[float, float], tuple[float, float]]:
    return ((1.0, 0.0), (0.0, 1.0))


@dataclass(frozen=True, slots=True)
class GoniometerCalibration:
    sensor_serial: str = ""
    zero_counts: tuple[float, float] = (0.0, 0.0)
    gain_deg_per_count: tuple[float, float] = (DEFAULT_DEG_PER_COUNT, DEFAULT_DEG_PER_COUNT)
    crosstalk: tuple[tuple[float, float], tuple[float, float]] = field(default_factory=_identity)

    def matrix(self) -> npt.NDArray[np.float64]:
        """The 2x2 matrix M with angle = M @ (raw - zero)."""
        crosstalk = np.asarray(self.crosstalk, dtype=np.float64)
        gains = np.diag(np.asarray(self.gain_deg_per_count, dtype=np.float64))
        product: npt.NDArray[np.float64] = crosstalk @ gains
        return product

    def apply(self, ch0: int, ch1: int) -> tuple[float, float]:
        # Written out by hand: this runs 1000 times a second, numpy would cost more than it saves.
        r0 = (ch0 - self.zero_counts[0]) * self.gain_deg_per_count[0]
        r1 = (ch1 - self.zero_counts[1]) * self.gain_deg_per_count[1]
        (a, b), (c, d) = self.crosstalk
        return (a * r0 + b * r1, c * r0 + d * r1)

    def with_zero(self, raw_at_neutral: npt.ArrayLike) -> GoniometerCalibration:
        """Zero from raw counts (n, 2) recorded while the wrist rests at neutral."""
        raw = np.asarray(raw_at_neutral, dtype=float).reshape(-1, 2)
        z = raw.mean(axis=0)
        return GoniometerCalibration(
            self.sensor_serial, (float(z[0]), float(z[1])), self.gain_deg_per_count, self.crosstalk
        )

    def with_moves(self, raw: npt.ArrayLike, true_deg: npt.ArrayLike) -> GoniometerCalibration:
        """Gain and crosstalk from moves with known angles (n, 2), least squares on M."""
        r = np.asarray(raw, dtype=float).reshape(-1, 2) - np.asarray(self.zero_counts)
        y = np.asarray(true_deg, dtype=float).reshape(-1, 2)
        if len(r) < 3 or np.linalg.matrix_rank(r) < 2:
            raise InputError("calibration needs moves in both planes (at least 3 distinct samples)")
        mt, *_ = np.linalg.lstsq(r, y, rcond=None)  # y = r @ M.T
        m = mt.T
        gain = np.diag(m).copy()
        if np.any(np.abs(gain) < 1e-12):
            raise InputError("calibration moves did not exercise both channels")
        c = m / gain[np.newaxis, :]
        return GoniometerCalibration(
            self.sensor_serial,
            self.zero_counts,
            (float(gain[0]), float(gain[1])),
            ((float(c[0, 0]), float(c[0, 1])), (float(c[1, 0]), float(c[1, 1]))),
        )

    def save(self, path: Path) -> None:
        doc = {
            "format": "sonojoint-goniometer-calibration",
            "version": FORMAT_VERSION,
            "sensor_serial": self.sensor_serial,
            "zero_counts": list(self.zero_counts),
            "gain_deg_per_count": list(self.gain_deg_per_count),
            "crosstalk": [list(row) for row in self.crosstalk],
        }
        path.write_text(json.dumps(doc, indent=2) + "\n")

    @classmethod
    def load(cls, path: Path, expect_serial: str | None = None) -> GoniometerCalibration:
        try:
            doc = json.loads(path.read_text())
            if doc.get("format") != "sonojoint-goniometer-calibration":
                raise InputError(f"{path}: not a goniometer calibration file")
            if doc.get("version") != FORMAT_VERSION:
                raise InputError(f"{path}: calibration version {doc.get('version')} unsupported")
            z, g, c = doc["zero_counts"], doc["gain_deg_per_count"], doc["crosstalk"]
            cal = cls(
                str(doc["sensor_serial"]),
                (float(z[0]), float(z[1])),
                (float(g[0]), float(g[1])),
                ((float(c[0][0]), float(c[0][1])), (float(c[1][0]), float(c[1][1]))),
            )
        except (OSError, ValueError, KeyError, IndexError, TypeError) as err:
            raise InputError(f"{path}: cannot read goniometer calibration ({err})") from err
        if expect_serial is not None and cal.sensor_serial != expect_serial:
            raise InputError(
                f"{path}: calibration is for sensor {cal.sensor_serial!r}, "
                f"the connected sensor is {expect_serial!r}: recalibrate"
            )
        return cal
