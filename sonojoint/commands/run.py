"""`sonojoint run --model FILE`: the headless firmware process (frames in, angles out on CAN).

Sources: `sim` (the simulated bridge through the real pyusb driver, imaging the simulated
participant), `usb` (a bridge found by --vid/--pid through pyusb's libusb backend, or the
simulated bridge plugged in as the backend: `--usb-backend sim`), `video:PATH` (a clip replayed
as a probe, as fast as the loop goes unless --realtime). With `--can virtual` the simulated
exoskeleton runs on the same in-process channel and its accepted frames are compared with the
truth (the participant's angle, or the CSV beside the video). SIGTERM and SIGINT stop the loop
cleanly: a last angle frame and heartbeat say STOPPED. The help text (`HELP`) is the user's
reference; docs/run.md says more.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from firmware_py.calibration.model_store import LiveProbe, ModelStore, check_live
from firmware_py.runtime.loop import Iteration, LoopConfig, RuntimeLoop, TimeBase
from hal.atomic_file import write_text_atomically
from hal.can_link import CanConfig, CanLink
from hal.device import ProbeSource
from hal.errors import InputError
from hal.types import Frame

from ..arguments import (
    add_usb_id_arguments,
    can_node_id,
    natural_int,
    parse_roi,
    positive_float,
    positive_int,
)
from ..clip_files import clip_inputs
from ..frame_log import FrameLog
from ..outputs import check_apart, check_not_inside, check_output_file, writing

if TYPE_CHECKING:
    from sim_devices.participant import ParticipantConfig

PERIOD_S = 1 / 63
USB_BACKEND_ENV = "SONOJOINT_USB_BACKEND"
USB_BACKENDS = ("libusb", "sim")

HELP = f"""\
The headless firmware: frames from a probe in, the wrist angle out over CAN, with a state
machine that flags every angle that must not be trusted (docs/state_machine.md).

sources (--source):
  sim          the simulated bridge through the real pyusb driver, imaging the simulated
               participant (--sim-seed, --sim-trial, --sim-cycles); as fast as the loop goes,
               on stream time, unless --realtime (paced at the frame rate, on the wall clock)
  usb          a probe bridge found by --vid/--pid (see lsusb) through pyusb. --usb-backend
               (default: ${USB_BACKEND_ENV}, else libusb) picks pyusb's backend: libusb for
               real hardware, or sim to plug the simulated bridge (IDs 1209:0001, real time,
               --sim-* apply) in instead, so the usb path runs without hardware
  video:PATH   a clip with <stem>.csv beside it, as in `evaluate` (--roi X,Y,W,H crops the
               B-mode image); as fast as the loop goes unless --realtime (original timestamps);
               the exoskeleton's RMSE is then against the CSV's angle

CAN (--can): virtual[:CHANNEL] (in-process; the simulated exoskeleton joins it and checks
every frame), socketcan:CHANNEL on a device, or any python-can INTERFACE:CHANNEL. python-can
also reads its own environment (CAN_CONFIG='{{"port": 43114}}' adds Bus options), which is how
udp_multicast:GROUP gives a bus that other processes on this host can listen to.

SIGTERM or SIGINT stops it cleanly: a last angle frame and heartbeat in the STOPPED state,
--json written, exit code 0. Bad input or a missing device: one line on stderr, exit code 2.
"""


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "run",
        help="the firmware: stream angles from the probe to the exoskeleton over CAN",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--model",
        required=True,
        metavar="REF",
        help="a model file (train --out, evaluate --save-model) or a model store id "
        "(`sonojoint models`; PARTICIPANT/latest works), checked against the probe's first frame",
    )
    p.add_argument(
        "--store",
        type=Path,
        metavar="DIR",
        help="the model store an id is looked up in (default $SONOJOINT_HOME or "
        "~/.local/share/sonojoint)",
    )
    p.add_argument("--source", default="sim", help="sim, usb or video:PATH (default sim)")
    p.add_argument("--can", default="virtual", help="virtual, socketcan:CHANNEL, IFACE:CHANNEL")
    p.add_argument(
        "--node", type=can_node_id, default=1, help="CANopen node ID (1..127, default 1)"
    )
    p.add_argument(
        "--exo-node", type=can_node_id, default=16, help="the exoskeleton's node ID (16)"
    )
    p.add_argument(
        "--seconds", type=positive_float, help="stop after this long (default: until SIGTERM)"
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write run statistics as JSON")
    p.add_argument(
        "--log-frames",
        type=Path,
        metavar="FILE.csv",
        help="one CSV row per loop iteration, streamed: frame, image age, the angle and flags "
        "sent, state, quality, latency, the E2E counter (columns: docs/run.md)",
    )
    p.add_argument("--roi", type=parse_roi, help="video: crop X,Y,W,H, as in evaluate")
    p.add_argument("--realtime", action="store_true", help="sim/video: pace at the frame rate")
    add_usb_id_arguments(p, "usb: the probe bridge's")
    p.add_argument(
        "--usb-backend",
        help=f"usb: pyusb backend, {' or '.join(USB_BACKENDS)} (default ${USB_BACKEND_ENV}, "
        "else libusb)",
    )
    p.add_argument(
        "--sim-seed", type=natural_int, default=0, help="sim: participant and phantom seed (0)"
    )
    p.add_argument(
        "--sim-trial", type=natural_int, default=1, help="sim: trial index (0 calibrates; 1)"
    )
    p.add_argument("--sim-cycles", type=positive_int, default=18, help="sim: cycles per trial (18)")
    p.set_defaults(run=run)


Truth = Callable[[Frame], float]


def _open_source(
    args: argparse.Namespace, frame_shape: tuple[int, int]
) -> tuple[ProbeSource, Truth | None, TimeBase]:
    spec: str = args.source
    realtime_base: TimeBase = "wall" if args.realtime else "stream"
    if spec == "sim":
        from ..runtime_sim import sim_probe

        # A model from a recorded session says the scale its images had: image the phantom
        # at that scale (demo and evaluate models record none: simulated_session's scale).
        scale = getattr(args, "model_mm_per_px", None)
        sim = sim_probe(
            frame_shape, args.sim_seed, args.sim_trial, args.sim_cycles, args.realtime, scale
        )
        return sim.probe, sim.truth, realtime_base
    if spec == "usb":
        if args.vid is None or args.pid is None:
            raise InputError("--source usb needs the bridge's --vid and --pid (see lsusb)")
        from hal.telemed import TelemedConfig, TelemedProbe

        config = TelemedConfig(args.vid, args.pid)
        if _usb_backend(args) == "libusb":
            return TelemedProbe(config), None, "wall"  # pyusb finds libusb itself
        from ..runtime_sim import sim_bridge, sim_session

        # Plugged in like hardware: real time, found (or not) by the IDs given.
        scale = getattr(args, "model_mm_per_px", None)
        session = sim_session(
            frame_shape, _sim_participant(args), args.sim_trial, prepare=True, mm_per_px=scale
        )
        bridge = sim_bridge(session, realtime=True)
        return TelemedProbe(config, bridge.backend), bridge.truth, "wall"
    if spec.startswith("video:") and len(spec) > len("video:"):
        from hal.video import open_clip
        from hal.video_source import VideoSource

        clip = open_clip(Path(spec[len("video:") :]), args.roi)
        source = VideoSource(clip, pace="original" if args.realtime else "fast")
        angles = clip.angle_deg
        has_angle = bool(len(angles)) and bool(math.isfinite(float(angles[0])))

        def truth(frame: Frame) -> float:
            return float(angles[frame.seq]) if frame.seq < len(angles) else math.nan

        return source, truth if has_angle else None, realtime_base
    raise InputError(f"--source {spec!r}: expected sim, usb or video:PATH")


def _usb_backend(args: argparse.Namespace) -> str:
    """--usb-backend, else $SONOJOINT_USB_BACKEND, else libusb."""
    option = getattr(args, "usb_backend", None)  # absent from Namespaces built by `demo`
    name = option or os.environ.get(USB_BACKEND_ENV) or "libusb"
    if name not in USB_BACKENDS:
        where = "--usb-backend" if option else f"${USB_BACKEND_ENV}"
        raise InputError(f"{where} {name!r}: expected {' or '.join(USB_BACKENDS)}")
    return name


def _sim_participant(args: argparse.Namespace) -> ParticipantConfig:
    from sim_devices.participant import ParticipantConfig

    return ParticipantConfig(seed=args.sim_seed, n_cycles=args.sim_cycles)


@contextmanager
def _stop_on_signals(loop: RuntimeLoop) -> Iterator[None]:
    """SIGTERM/SIGINT set the loop's stop flag (the loop ends with a STOPPED frame)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        loop.request_stop()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run(args: argparse.Namespace) -> int:
    log_path: Path | None = getattr(args, "log_frames", None)  # absent from demo's Namespace
    if args.json is not None:
        check_output_file(args.json, "--json")
    if log_path is not None:
        check_output_file(log_path, "--log-frames")
    # A path or a store id; the checksum and format version are verified on load.
    store = ModelStore(getattr(args, "store", None))
    model_path = store.resolve(args.model)
    model = store.load(model_path)
    if Path(str(args.model)).expanduser() != model_path:  # an id or P/latest: say which file
        print(f"model {args.model}: {model_path}")
    outputs = {"--json": args.json, "--log-frames": log_path}
    if any(path is not None for path in outputs.values()):
        inputs = [model_path]
        if args.source.startswith("video:"):
            inputs += clip_inputs(Path(args.source.removeprefix("video:")))
        check_apart(outputs, inputs)
        for what, path in outputs.items():
            if path is not None:
                check_not_inside(path, what, store.models_dir, "the model store")
    estimator = model.to_estimator()
    frame_shape = model.keyframes.images[0].shape
    args.model_mm_per_px = (model.metadata.get("geometry") or {}).get("mm_per_px_x")
    can_config = CanConfig.from_spec(args.can, node_id=args.node, exo_node_id=args.exo_node)
    source, truth, time_base = _open_source(args, (int(frame_shape[0]), int(frame_shape[1])))
    period_s = 1.0 / model.fs_hz if model.fs_hz > 0 else PERIOD_S
    config = LoopConfig(period_s=period_s, time_base=time_base, max_seconds=args.seconds)
    exo = None
    log = None
    hooks: list[Callable[[Iteration], None]] = []
    with ExitStack() as stack:
        link = stack.enter_context(CanLink(can_config))
        if can_config.interface == "virtual":
            from ..runtime_sim import ExoHarness

            exo = ExoHarness(can_config.channel, args.node, args.exo_node, truth, period_s)
            stack.callback(exo.close)
            hooks.append(exo)
        if log_path is not None:
            log = stack.enter_context(FrameLog(log_path))
            hooks.append(log)
        loop = RuntimeLoop(source, estimator, link, config, on_iteration=_each(hooks))
        stack.enter_context(source)
        source.start()
        # The model only fits the image it was trained on: the first frame's probe settings
        # and geometry must match what the model recorded, before anything is streamed.
        first = source.read(max(config.period_s * 50, 1.0))
        roi = dataclasses.asdict(args.roi) if args.roi else None
        live = LiveProbe.from_frame(first, roi, scale_known=source.kind != "replay")
        check_live(model, live, f"model {args.model}")
        with _stop_on_signals(loop):
            loop.run(first)
    summary: dict[str, Any] = {"model": str(args.model), "model_file": str(model_path)}
    summary.update(source=args.source, can=args.can)
    summary.update(loop.summary())
    summary["source_health"] = source.health.as_dict()
    if log is not None:
        summary["log_frames"] = {
            "file": str(log_path),
            "rows": log.rows,
            "lost_rows": log.lost_rows,
            "error": log.error,
        }
    if exo is not None:
        summary["exoskeleton"] = exo.summary()
    lat = summary["latency_ms"]
    print(
        f"{summary['frames']} frames in {summary['wall_s']:.1f} s ({summary['rate_hz']:.1f}/s), "
        f"latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms max {lat['max']:.1f} ms, "
        f"frame work p99 {summary['frame_work_ms']['p99']:.1f} ms, "
        f"{summary['overruns']} overruns, final state {summary['final_state']} "
        f"({summary['stop_reason']})"
    )
    age = summary["image_age_ms"]
    print(
        f"image age (imaging to CAN send) p50 {age['p50']:.1f} ms p99 {age['p99']:.1f} ms "
        f"max {age['max']:.1f} ms, bound {age['bound']:.1f} ms; {summary['late_skipped']} late "
        f"frames skipped, {summary['source_health']['skipped']} skipped by the driver"
    )
    lost = {k: v for k, v in summary["source_health"].items() if k != "samples" and v}
    if lost:  # every loss said, with its counter's name (hal/device.py HealthCounters)
        print("probe: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in lost.items()))
    if log is not None:
        if log.error is not None:
            print(f"warning: {log.error}; {log.lost_rows} iterations not logged")
        else:
            print(f"wrote {log.rows} rows to {log_path}")
    if (note := link.receive_note()) is not None:
        print(note)
    quality = summary["quality"]
    if quality["mean"] is not None:
        mean, least = quality["mean"], quality["min"]
        print(f"quality (1: as at calibration) mean {mean:.2f}, min {least:.2f}")
    if exo is not None:
        e = summary["exoskeleton"]
        print(
            f"exoskeleton: {e['accepted']} accepted, {e['e2e_failures']} E2E failures, "
            f"RMSE vs truth {e['rmse_deg']:.2f} deg over {e['n_compared']} frames"
        )
    if args.json:
        text = json.dumps(_plain(summary), indent=2, allow_nan=False) + "\n"
        with writing(args.json, "--json"):
            write_text_atomically(args.json, text)
        print(f"wrote {args.json}")
    return 0


def _each(hooks: list[Callable[[Iteration], None]]) -> Callable[[Iteration], None] | None:
    """One `on_iteration` hook calling each of `hooks` in turn (None: none)."""
    if not hooks:
        return None

    def call(it: Iteration) -> None:
        for hook in hooks:
            hook(it)

    return call


def _plain(value: object) -> object:
    """JSON-safe: NaN and infinities (e.g. an RMSE over nothing) become null."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)
