"""What the wizard is asked to do (options) and what it has found out so far (state).

Options come from `sonojoint calibrate`'s arguments; the state is filled in screen by screen
(devices, goniometer zero, the session recorded, the training report, the saved model) and read
by the screens after them. Only the UI thread touches the state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from firmware_py.calibration.training import TrainingThresholds
from hal.calibration import GoniometerCalibration

if TYPE_CHECKING:
    from .rig import Rig


@dataclass(frozen=True)
class WizardOptions:
    sim: bool = False  # simulated devices even if hardware is there
    speed: float = 1.0  # simulated devices only: time runs this many times faster
    participant: str = "P001"
    store: Path | None = None  # model store root; None: the default (SONOJOINT_HOME, ~/.local)
    trials: int = 5
    cycles: int = 18
    seed: int = 0  # simulated participant and phantom; the plan's amplitudes
    vid: int | None = None  # real probe bridge USB IDs
    pid: int | None = None
    port: str | None = None  # real goniometer adapter's serial port
    gonio_calibration: Path | None = None  # its calibration file (hal.calibration), if any
    can: str | None = None  # CAN spec for going live; None: virtual with simulated devices
    node: int = 1
    sim_height_px: int = 256  # simulated probe image depth in pixels (width follows)
    max_points: int = 1000  # Shi–Tomasi corners (tests use fewer, to train faster)
    # Ridge lambda of the trained model: cross-validated by default, as `sonojoint train`.
    lam: float | Literal["auto"] = "auto"
    rest_s: float | None = None  # rest between trials; None: the plan's default
    countdown_s: float | None = None  # countdown before each trial; None: the plan's default
    live: bool = True  # False: no devices, no timers (stable snapshots of the screens)
    live_seconds: float | None = None  # go-live: stop streaming after this long (tests)
    # When a trained model is refused (as `sonojoint train`'s --min-points/--max-rmse/--min-r2).
    thresholds: TrainingThresholds = field(default_factory=TrainingThresholds)


@dataclass
class WizardState:
    rig: Rig | None = None
    calibration: GoniometerCalibration | None = None  # after the zero
    session_path: Path | None = None
    report: Any = None  # training.TrainingReport
    model_ref: str | None = None  # the saved model (store entry id or path)
    model_path: Path | None = None
