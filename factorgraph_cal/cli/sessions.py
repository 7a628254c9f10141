"""``fgcal simulate`` and ``fgcal detect``: commands that write a new session."""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import replace
from pathlib import Path

from factorgraph_cal.cli.common import EXIT_OK, _count, _kept_note, _say
from factorgraph_cal.images import identify
from factorgraph_cal.io.atomic import refuse_input_overlap
from factorgraph_cal.io.outputs import OutputDir
from factorgraph_cal.io.session import read_session, write_session_files
from factorgraph_cal.io.tables import SessionError
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.simulation.unit import move_cameras, unit_config


def add_unit_argument(p) -> None:
    """``fgcal simulate --unit OTHER/truth.toml`` (the parser of cli/main.py adds it with this)."""
    p.add_argument("--unit", type=Path, metavar="OTHER/truth.toml",
                   help="simulate another night of the unit of an earlier simulated session: its true cameras "
                        "(orientations, intrinsics, sensors), new sky, noise, seed and nominal values")
    p.add_argument("--turn", type=_camera_move(3, "X,Y,Z", "arc-seconds about the camera's own x, y, z axes"),
                   action="append", default=[], metavar="CAM=X,Y,Z",
                   help="with --unit: the unit's camera CAM turned by X, Y, Z arc-seconds about its own axes "
                        "(R_vf_cam Exp(ω)) before this night (truth.toml holds the turned camera); repeat for "
                        "other cameras; not the reference camera (its orientation is VF itself)")
    p.add_argument("--shift", type=_camera_move(2, "DX,DY", "pixels"), action="append", default=[],
                   metavar="CAM=DX,DY",
                   help="with --unit: the principal point of the unit's camera CAM shifted by DX, DY px; repeatable")


_CAMERA_ID = re.compile(r"[A-Za-z0-9_-]+")


def _camera_move(n: int, form: str, unit: str):
    """argparse type of --turn/--shift: ``CAM=v1,…,vn`` → (CAM, (v1, …, vn)), finite numbers."""
    def parse(text: str):
        cid, eq, rest = text.partition("=")
        vals = rest.split(",") if eq else []
        try:
            v = tuple(float(x) for x in vals)
        except ValueError:
            v = ()
        if not _CAMERA_ID.fullmatch(cid) or len(v) != n or not all(abs(x) < 1e9 for x in v):
            raise argparse.ArgumentTypeError(f"expected CAM={form} ({n} finite numbers, {unit}), got {text!r}")
        return cid, v
    return parse


def _moves(pairs, option: str) -> dict:
    """camera → move of repeated --turn/--shift options; a camera named twice is an error."""
    out = {}
    for cid, v in pairs:
        if cid in out:
            raise sim.ConfigError(f"{option} {cid}=…: given twice; give each camera's {option[2:]} once")
        out[cid] = v
    return out


def cmd_simulate(args) -> int:
    """Simulate a session with known truth and write it."""
    say = _say(args)
    cfg = sim.load_config(args.preset, args.config)
    unit = getattr(args, "unit", None)
    turns, shifts = _moves(getattr(args, "turn", []), "--turn"), _moves(getattr(args, "shift", []), "--shift")
    if (turns or shifts) and unit is None:
        raise sim.ConfigError(f"{'--turn' if turns else '--shift'}: moves a camera of the unit given by --unit "
                              "(another night of that unit, after the camera moved); give --unit OTHER/truth.toml")
    if unit is not None:
        cfg = move_cameras(unit_config(cfg, unit), turns, shifts)
    if args.config is not None:
        refuse_input_overlap(args.output, [args.config], "new session")
    if unit is not None:
        refuse_input_overlap(args.output, [Path(unit) if Path(unit).is_dir() else Path(unit).parent], "new session")
    with OutputDir(args.output, "session", say=say) as od:  # claimed before the simulation runs
        say(f"simulating preset {args.preset!r}" + (f" with {args.config}" if args.config else "")
            + (f", the unit of {unit}" if unit is not None else "")
            + "".join(f", {c} turned {', '.join(f'{x:g}' for x in w)}″" for c, w in turns.items())
            + "".join(f", {c}'s principal point shifted {', '.join(f'{x:g}' for x in s)} px" for c, s in shifts.items())
            + f", seed {args.seed}")
        result = sim.simulate(cfg, seed=args.seed, images=args.images, progress=say)
        out = sim.write_simulation(result, od)
        _kept_note(od, say)
    s = result.session
    print(f"wrote {out}: {_count(len(s.cameras), 'camera')}, {_count(len(s.frames), 'frame')}, "
          f"{_count(len(s.detections), 'detection')}"
          f" ({len(result.wrong_rows)} wrong identifications)" + (f", {len(result.image_arrays)} images" if args.images else ""))
    return EXIT_OK


def cmd_detect(args) -> int:
    """Detect and identify the stars of a session's images; write a new session with detections.csv."""
    say = _say(args)
    session = read_session(args.session)
    if not session.images:
        raise SessionError(args.session, "", "the session has no images/<camera>/<frame> files to detect stars in")
    src = Path(args.session).resolve()
    out = args.output or src.parent / f"{src.name}-detected"
    refuse_input_overlap(out, [src], "new session")
    with OutputDir(out, "session", say=say) as od:  # claimed before the detection runs
        say(f"detecting stars in {_count(len(session.images), 'image')} of {_count(len(session.cameras), 'camera')}")
        dets, report = identify.detect_session(session, say=say, k_sigma=args.k_sigma,
                                      matched_filter_sigma_px=args.matched_filter_sigma_px,
                                      median_background=args.median_background, keep_saturated=args.keep_saturated,
                                      max_centroids=args.max_centroids, deblend=not args.no_deblend)
        write_session_files(replace(session, detections=dets), od)
        od.commit()
        _kept_note(od, say)
    for line in report.lines():
        print(line)
    if report.n_identified == 0:
        print(f"fgcal: warning: no star was identified in any image ({report.n_detections} detections); "
              "check --k-sigma, --max-centroids and the cameras' focal lengths in session.toml", file=sys.stderr)
    print(f"wrote {out} (images copied, detections.csv with star_id)")
    return EXIT_OK
