"""`sonojoint models`: the models in the store, oldest first, with what they were trained on."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from firmware_py.calibration.model_store import ModelEntry, ModelStore, default_store_root
from hal.errors import InputError

from ..report import plain_json

HELP = """\
Lists the models of the model store (--store DIR, default $SONOJOINT_HOME or
~/.local/share/sonojoint): the id that `sonojoint run --model ID` takes, the participant, when it
was trained, the probe settings and image geometry it must be run with, its validation RMSE
(stream protocol) and how many tracked points it uses. A file that cannot be read is listed
with the reason. Read from each file's header only: `sonojoint run` verifies the checksum.
"""

# The probe settings worth a column, in the order a clinician reads them, with their units.
SHOWN = (("frequency_mhz", "MHz"), ("depth_mm", "mm"), ("gain_pct", "%"), ("power_db", "dB"))


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "models",
        help="list the stored models (id, participant, probe settings, geometry, RMSE)",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--store", type=Path, metavar="DIR", help="model store (default above)")
    p.add_argument("--participant", metavar="ID", help="only this participant's models")
    p.add_argument("--json", action="store_true", help="print the list as JSON")
    p.set_defaults(run=run)


def probe_text(entry: ModelEntry) -> str:
    parts = [f"{entry.probe[k]:g} {unit}" for k, unit in SHOWN if k in entry.probe]
    return ", ".join(parts) or "-"


def geometry_text(entry: ModelEntry) -> str:
    g = entry.geometry
    if "width_px" not in g:
        return "-"
    scale = g.get("mm_per_px_x")
    return f"{g['width_px']}x{g['height_px']}" + (f" {scale:.4g} mm/px" if scale else "")


def table(entries: list[ModelEntry]) -> str:
    rows = [("id", "participant", "created (UTC)", "probe", "geometry", "RMSE deg", "points")]
    for e in entries:
        if e.problem:
            rows.append((e.id, e.participant_id, "-", f"unreadable: {e.problem}", "", "", ""))
            continue
        rmse = f"{e.rmse_deg:.2f}" if e.rmse_deg is not None else "-"
        points = str(e.points) if e.points is not None else "-"
        created = e.created_utc[:19].replace("T", " ")
        rows.append(
            (e.id, e.participant_id, created, probe_text(e), geometry_text(e), rmse, points)
        )
    widths = [max(len(r[i]) for r in rows if not r[3].startswith("unreadable")) for i in range(7)]
    lines = []
    for r in rows:
        if r[3].startswith("unreadable"):
            lines.append(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[3]}")
        else:
            lines.append("  ".join(f"{c:<{w}}" for c, w in zip(r, widths, strict=True)).rstrip())
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    store = ModelStore(args.store or default_store_root())
    for folder in (store.root, store.models_dir):
        if folder.exists() and not folder.is_dir():
            raise InputError(f"--store {store.root}: {folder} is not a folder")
    entries = store.list(args.participant)
    if args.json:
        doc = {"store": str(store.root), "models": [e.as_dict() for e in entries]}
        print(json.dumps(plain_json(doc), indent=2, allow_nan=False))
        return 0
    if not entries:
        who = f" for participant {args.participant}" if args.participant else ""
        print(f"no models{who} in {store.root} (sonojoint train saves them there)")
        return 0
    print(f"{len(entries)} model(s) in {store.root}")
    print(table(entries))
    return 0
