"""Where one runtime loop iteration spends its time beyond one bare LK pass, and what could go.

bench_runtime measures a whole `RuntimeLoop.step()` at about 1.5x one bare `calcOpticalFlowPyrLK`
pass, of which the frame's latency (frame to angle frame sent) is about 1.2x: the registration
runs after the send. This splits the whole step, frame by frame in one run, on the frames that
bench starts with (512x512, up to 1000 points, simulated phantom):

- `f2f`: the tracker's frame-to-frame LK pass (all points, 3 levels): the bare pass itself;
- `reg`: its registration LK pass (a quarter of the points, from the nearest keyframe, 1 level,
  up to 30 iterations, starting from the frame-to-frame estimate);
- `rest`: everything else in the step, split into the keyframe search, the blank and frozen
  checks, the state machine, the CAN angle frame (cantools encode, E2E, send on `virtual`), the
  link poll, and `rest_other` (features, prediction, loop bookkeeping, the timing itself).

(The parts are timed by wrapping those methods on their instances; the step is otherwise the
real one.) Then, on the same frames, interleaved, the registration pass as the
tracker calls it (`reg_plain`) and the cuts worth weighing:

- `reg_1_point`: the same call with one point: the fixed cost of a call, which is OpenCV
  building both images' pyramids and the Scharr derivatives of the keyframe inside it;
- `reg_10_iterations`: 10 LK iterations instead of 30;
- `reg_level_0`: no pyramid level above the base.

Sharing one pyramid between the two passes (and caching the keyframes') could remove at most
that fixed cost, but OpenCV's Python binding cannot pass the pyramids of
`buildOpticalFlowPyramid` to `calcOpticalFlowPyrLK` (opencv/opencv#4777, still open; checked
here: "prevImg is not a numerical tuple"), so it is bounded by `reg_1_point`, not measured.

Run: ``python -m bench.profile_runtime [--frames N]``. Not a test: nothing is asserted; ratios
are of medians measured in the same run, so machine load moves them less than absolute times.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from firmware_py.cores import with_one_blas_thread
from hal.video_source import EndOfStreamError

from .bench_runtime import LK, ListSource, _loop, _model

WIN = LK["winSize"]


def _time_calls(
    owner: Any, method: str, log: dict[str, float], key: Callable[[dict[str, Any]], str]
) -> None:
    """Wrap `owner.method` (on the instance) to add each call's duration to `log[key(kwargs)]`."""
    inner: Callable[..., Any] = getattr(owner, method)

    def timed(*args: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        out = inner(*args, **kw)
        name = key(kw)
        log[name] = log.get(name, 0.0) + time.perf_counter() - t0
        return out

    setattr(owner, method, timed)


def _constant(name: str) -> Callable[[dict[str, Any]], str]:
    """A `key` for `_time_calls` that files every call under `name`."""
    return lambda kw: name


# What `rest` is made of: the calls of one step outside the two LK passes, by name.
REST_PARTS = {
    "keyframe_search": ("tracker.keyframes", "nearest_by_points"),
    "image_blank": ("images", "blank"),
    "image_frozen": ("images", "frozen"),
    "can_angle_send": ("link", "send_angle"),
    "can_poll": ("link", "poll"),
    "state_machine": ("sm", "update"),
}


@with_one_blas_thread  # as RuntimeLoop.run runs (firmware_py/cores.py)
def profile(size: int = 512, corners: int = 1000, frames: int | None = None) -> dict[str, Any]:
    estimator, images = _model(size, corners)
    n = len(images) if frames is None else min(frames, len(images))
    loop, link = _loop(estimator, ListSource(images, n), f"bench-prof-{os.getpid()}")
    tracker = estimator.tracker
    c = tracker.config
    loop.start(loop.source.read(1.0))
    log: dict[str, float] = {}
    # Frame-to-frame passes have no initial flow; registrations start from one.
    _time_calls(tracker, "_lk_pass", log, lambda kw: "f2f" if kw.get("initial") is None else "reg")
    owners = {
        "tracker.keyframes": tracker.keyframes, "images": loop.images, "link": link, "sm": loop.sm
    }  # fmt: skip
    for part, (owner, method) in REST_PARTS.items():
        _time_calls(owners[owner], method, log, _constant(part))
    rows: dict[str, list[float]] = {}

    def put(name: str, seconds: float) -> None:
        rows.setdefault(name, []).append(seconds * 1e3)

    previous = images[0]
    crit_reg = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, c.register_iterations, 0.01)
    crit_10 = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.01)
    try:
        for k in range(1, n):
            image = images[k % len(images)]
            points = tracker.points[tracker.healthy].reshape(-1, 1, 2).astype(np.float32)
            t0 = time.perf_counter()
            cv2.calcOpticalFlowPyrLK(previous, image, points, None, **LK)
            put("bare_lk", time.perf_counter() - t0)

            log.clear()
            t0 = time.perf_counter()
            loop.step()
            step = time.perf_counter() - t0
            put("step", step)
            put("f2f", log.get("f2f", 0.0))
            put("reg", log.get("reg", 0.0))
            put("rest", step - log.get("f2f", 0.0) - log.get("reg", 0.0))
            for part in REST_PARTS:
                put(part, log.get(part, 0.0))
            put("rest_other", step - sum(log.values()))

            # The registration pass as the tracker makes it on this frame, and its cuts.
            index, _ = tracker.keyframes.nearest_by_points(tracker.points, tracker.healthy)
            share = np.arange(k % c.register_share, tracker.n_points, c.register_share)
            start = tracker.keyframes.points[index][share].reshape(-1, 1, 2)
            initial = tracker.points[share].reshape(-1, 1, 2)
            source = tracker.keyframes.images[index]
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
            for name, pts, guess, level, crit in (
                ("reg_plain", start, initial, c.register_level, crit_reg),
                ("reg_1_point", start[:1], initial[:1], c.register_level, crit_reg),
                ("reg_10_iterations", start, initial, c.register_level, crit_10),
                ("reg_level_0", start, initial, 0, crit_reg),
            ):
                t0 = time.perf_counter()
                cv2.calcOpticalFlowPyrLK(
                    source, image, pts, guess.copy(), winSize=WIN, maxLevel=level,
                    criteria=crit, flags=flags,
                )  # fmt: skip
                put(name, time.perf_counter() - t0)
            previous = image
    except EndOfStreamError:
        pass
    finally:
        link.bus.shutdown()
    med = {name: float(np.median(v[10:])) for name, v in rows.items()}
    # Shares of the time are from sums (means add up, medians do not).
    total = {name: float(np.sum(v[10:])) for name, v in rows.items()}
    bare = med["bare_lk"]
    excess = total["step"] - total["bare_lk"]
    without_reg = med["step"] - med["reg"]
    return {
        "size": size,
        "points": int(estimator.kept.sum()),
        "frames": len(rows["step"]) - 10,
        "median_ms": med,
        "step_p99_ms": float(np.percentile(rows["step"][10:], 99)),
        "bare_lk_p99_ms": float(np.percentile(rows["bare_lk"][10:], 99)),
        "ratio_step": med["step"] / bare,
        "mean_ratio_step": total["step"] / total["bare_lk"],
        "share_of_excess": {  # of the summed time of the step beyond the summed bare passes
            "reg": total["reg"] / excess,
            "rest": total["rest"] / excess,
            "f2f_minus_bare": (total["f2f"] - total["bare_lk"]) / excess,
        },
        "reg_fixed_share": med["reg_1_point"] / med["reg_plain"],
        "ratio_without_registration": without_reg / bare,
        "ratio_with_10_iterations": (without_reg + med["reg_10_iterations"]) / bare,
        "ratio_with_level_0": (without_reg + med["reg_level_0"]) / bare,
        "ratio_registering_every_other_frame": (without_reg + med["reg"] / 2) / bare,
        "load_avg": os.getloadavg(),
    }


def report(r: dict[str, Any]) -> None:
    m = r["median_ms"]
    print(f"\nRuntime step profile, {r['size']} px, {r['points']} points, {r['frames']} frames")
    print(
        f"  step {m['step']:.2f} ms = f2f LK {m['f2f']:.2f} + registration LK {m['reg']:.2f} + "
        f"rest {m['rest']:.2f} (medians); bare LK {m['bare_lk']:.2f} ms; ratio "
        f"{r['ratio_step']:.2f}x; p99 step {r['step_p99_ms']:.2f}, bare {r['bare_lk_p99_ms']:.2f}"
    )
    s = r["share_of_excess"]
    print(
        f"  in total time the step is {r['mean_ratio_step']:.2f}x the bare passes; of the excess:"
        f" registration {100 * s['reg']:.0f} %, rest "
        f"{100 * s['rest']:.0f} %, f2f - bare {100 * s['f2f_minus_bare']:.0f} %"
    )
    parts = ", ".join(f"{p} {m[p]:.3f}" for p in (*REST_PARTS, "rest_other"))
    print(f"  rest (ms, medians): {parts}")
    print(
        f"  registration pass {m['reg_plain']:.2f} ms, of which fixed (1 point) "
        f"{m['reg_1_point']:.2f} ({100 * r['reg_fixed_share']:.0f} %); 10 iterations "
        f"{m['reg_10_iterations']:.2f}, level 0 {m['reg_level_0']:.2f}"
    )
    print(
        f"  ratio to bare LK without registration {r['ratio_without_registration']:.2f}x, with 10 "
        f"iterations {r['ratio_with_10_iterations']:.2f}x, level 0 {r['ratio_with_level_0']:.2f}x,"
        f" registering every other frame {r['ratio_registering_every_other_frame']:.2f}x; "
        f"load {r['load_avg']}"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.profile_runtime")
    parser.add_argument("--frames", type=int, help="at most this many frames (default: 252)")
    args = parser.parse_args(argv)
    report(profile(frames=args.frames))


if __name__ == "__main__":
    main()
