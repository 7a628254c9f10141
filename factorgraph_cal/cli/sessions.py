"""``fgcal simulate`` and ``fgcal detect``: commands that write a new session."""

from __future__ import annotations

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
from factorgraph_cal.simulation.unit import unit_config


def add_unit_argument(p) -> None:
    """``fgcal simulate --unit OTHER/truth.toml`` (the parser of cli/main.py adds it with this)."""
    p.add_argument("--unit", type=Path, metavar="OTHER/truth.toml",
                   help="simulate another night of the unit of an earlier simulated session: its true cameras "
                        "(orientations, intrinsics, sensors), new sky, noise, seed and nominal values")


def cmd_simulate(args) -> int:
    """Simulate a session with known truth and write it."""
    say = _say(args)
    cfg = sim.load_config(args.preset, args.config)
    unit = getattr(args, "unit", None)
    if unit is not None:
        cfg = unit_config(cfg, unit)
    if args.config is not None:
        refuse_input_overlap(args.output, [args.config], "new session")
    if unit is not None:
        refuse_input_overlap(args.output, [Path(unit) if Path(unit).is_dir() else Path(unit).parent], "new session")
    with OutputDir(args.output, "session", say=say) as od:  # claimed before the simulation runs
        say(f"simulating preset {args.preset!r}" + (f" with {args.config}" if args.config else "")
            + (f", the unit of {unit}" if unit is not None else "") + f", seed {args.seed}")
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
