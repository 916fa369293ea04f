"""Run every benchmark, print its tables, and write bench/results.json.

    python -m bench                      # all of them
    python -m bench pipeline evaluate    # some of them (names without the bench_ prefix)
    python -m bench --quick              # real-data accuracy on the passive split only
                                         # (the fault matrix: its own --quick)

A bench that fails is recorded with its error and the others still run. The real-data benches
share one in-memory cache of decoded clips and of stream results, so running them together
costs less than running them one by one.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

BENCH_DIR = Path(importlib.import_module("bench").__file__ or ".").resolve().parent
RESULTS = BENCH_DIR / "results.json"
NAMES = (
    "ridge",
    "hblock",
    "hal",
    "can",
    "pipeline",
    "baseline_paper",
    "evaluate",
    "filters",
    "runtime",
    "drift",
    "lambda",
    "quality",
    "faults",
)


def _module(name: str) -> Any:
    return importlib.import_module(f"bench.{name if name == 'baseline_paper' else 'bench_' + name}")


def _print_ridge(result: dict[str, Any]) -> None:
    print("\nRidge fit (bench_ridge): fit_ridge vs the plainest primal solve, same data")
    for case, c in result["cases"].items():
        print(
            f"  {case:<20} auto/base {c['ratio_auto']:.2f}x, lam=10/base {c['ratio_lam10']:.2f}x "
            f"(baseline {c['baseline_s']:.3f} s, {c['solver']}), target <= "
            f"{result['target_ratio']}x {'MET' if c['meets_target'] else 'MISSED'}"
        )


def _print_hal(result: dict[str, Any]) -> None:
    print("\nHAL (bench_hal):")
    for key, value in result.items():
        shown = f"{value:,.2f}" if isinstance(value, float) else str(value)
        print(f"  {key:<40} {shown}")


def _reporter(name: str, module: Any) -> Callable[[dict[str, Any]], None]:
    if hasattr(module, "report"):
        report: Callable[[dict[str, Any]], None] = module.report
        return report
    return {"ridge": _print_ridge, "hal": _print_hal}.get(name, lambda r: print(r))


def _jsonable(value: Any) -> Any:
    """Numpy scalars and arrays, tuples and non-finite floats as plain JSON values."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _jsonable(value.tolist())
    if isinstance(value, float) and value != value:  # NaN
        return None
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"some of {', '.join(NAMES)}")
    parser.add_argument("--quick", action="store_true", help="real-data splits: passive only")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where the JSON goes")
    args = parser.parse_args(argv)
    names = args.names or list(NAMES)
    command = shlex.join(["python", "-m", "bench", *(sys.argv[1:] if argv is None else argv)])
    unknown = sorted(set(names) - set(NAMES))
    if unknown:
        parser.error(f"unknown bench(es) {', '.join(unknown)}; choose from {', '.join(NAMES)}")
    from bench.bench_pipeline import commit  # here, not at the top: --help needs no OpenCV

    results: dict[str, Any] = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "commit": commit(),
        "cpus": os.cpu_count(),
        "quick": args.quick,
        "benches": {},
    }
    failed = 0
    for name in names:
        t0 = time.perf_counter()
        try:
            module = _module(name)
            if args.quick and name in ("pipeline", "baseline_paper", "quality"):
                from bench.bench_pipeline import PASSIVE

                result = module.run(splits=(PASSIVE,))
            elif name == "faults":
                result = module.run(quick=args.quick, command=command)
            else:
                result = module.run()
            _reporter(name, module)(result)
            results["benches"][name] = result
        except Exception as err:
            failed += 1
            traceback.print_exc()
            results["benches"][name] = {"error": f"{type(err).__name__}: {err}"}
        results["benches"][name]["wall_s"] = round(time.perf_counter() - t0, 1)
        sys.stdout.flush()
    results["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    args.out.write_text(json.dumps(_jsonable(results), indent=1) + "\n")
    print(f"\nwrote {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
