"""Small synthetic images and clips for tests: textured scenes with known motion."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt


def texture(size: int = 256, seed: int = 0) -> npt.NDArray[np.uint8]:
    """Blurred random texture with plenty of Shi–Tomasi corners."""
    rng = np.random.default_rng(seed)
    noise = rng.random((size, size)).astype(np.float32)
    blurred = np.asarray(cv2.GaussianBlur(noise, (0, 0), 2.0), dtype=np.float32)
    blurred -= blurred.min()
    blurred /= blurred.max()
    return (blurred * 255).astype(np.uint8)


def warp(
    image: npt.NDArray[np.uint8],
    dx: float = 0.0,
    dy: float = 0.0,
    rotation_deg: float = 0.0,
    stretch_x: float = 1.0,
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64]]:
    """The image stretched along x and rotated about its centre, then translated; and the 2x3
    matrix."""
    h, w = image.shape
    matrix = np.asarray(
        cv2.getRotationMatrix2D((w / 2, h / 2), rotation_deg, 1.0), dtype=np.float64
    )
    matrix[:, 0] *= stretch_x
    centre = np.array([w / 2, h / 2])
    matrix[:, 2] += centre - matrix @ np.append(centre, 1.0)  # the centre stays put
    matrix[:, 2] += (dx, dy)
    moved = cv2.warpAffine(
        image, matrix, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )
    return np.asarray(moved, dtype=np.uint8), matrix


def write_clip(
    folder: Path,
    name: str,
    frames: list[npt.NDArray[np.uint8]],
    t_s: npt.NDArray[np.float64],
    angle_deg: npt.NDArray[np.float64],
    with_frame_column: bool = True,
    fps: float = 63.0,
) -> Path:
    """An MJPG .avi (grey frames stored as colour, as screen captures are) and its CSV."""
    h, w = frames[0].shape
    path = folder / f"{name}.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (w, h))
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    with (folder / f"{name}.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(
            ["frame", "time_s", "angle_deg"] if with_frame_column else ["time_s", "angle_deg"]
        )
        for i, (t, a) in enumerate(zip(t_s, angle_deg, strict=True)):
            out.writerow(
                [i, f"{t:.6f}", f"{a:.6f}"] if with_frame_column else [f"{t:.6f}", f"{a:.6f}"]
            )
    return path


def moving_clip(
    folder: Path, name: str, n: int = 40, size: int = 128, seed: int = 0, t0_s: float = 0.0
) -> Path:
    """A clip whose texture slides sideways and stretches in proportion to a sine angle.

    Both are linear in the angle, so learnable. The stretch is there because muscle deforms as
    the joint turns: with a slide alone the angle would live in a pure translation of the whole
    view, which translation-invariant features ignore by design (they read it as probe slip).
    """
    base = texture(size + 40, seed)
    t_s = t0_s + np.arange(n) / 63.0
    angle = 30.0 * np.sin(2 * np.pi * 0.5 * t_s)
    centre = (size + 40) / 2
    frames: list[npt.NDArray[np.uint8]] = []
    for a in angle:
        stretch = 1.0 + a / 300.0  # +/-10 % at +/-30 deg: +/-6 px at the edges of 128 px
        matrix = np.array([[stretch, 0.0, centre * (1.0 - stretch) + a / 6.0], [0.0, 1.0, 0.0]])
        moved = cv2.warpAffine(
            base, matrix, base.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
        )
        frames.append(np.asarray(moved[20 : 20 + size, 20 : 20 + size], dtype=np.uint8))
    return write_clip(folder, name, frames, t_s, angle)
