"""``fgcal evaluate SESSION RESULTS [--json FILE]``: a calibration of a simulated session scored against
its truth.toml (analysis/truth_score.py): per camera the mapping error against the truth with the
predicted one, the clock offsets', and the IMU's R_vf_mf and gyro bias error where there is one."""

from __future__ import annotations

import json
from pathlib import Path

from factorgraph_cal.analysis import truth_score
from factorgraph_cal.cli.common import EXIT_OK, printable
from factorgraph_cal.io.atomic import check_single_file_target, refuse_input_overlap, staged_file
from factorgraph_cal.io.results import read_results
from factorgraph_cal.io.session import read_session

EVALUATE_FORMAT = "factorgraph-cal-evaluate/1"


def add_evaluate_parser(sub):
    """``fgcal evaluate`` (cli/main.py registers it with this)."""
    p = sub.add_parser("evaluate", help="score a calibration of a simulated session against its truth",
                       description="Score a calibration against the truth.toml of the simulated session it "
                                   "calibrated: per camera the raster → VF mapping error over the sensor (one rotation "
                                   "common to all cameras removed) with the error its covariance predicts; the clock "
                                   "offsets' errors; with an IMU, R_vf_mf's and the gyro bias's errors with their σ.")
    p.set_defaults(func=cmd_evaluate)
    p.add_argument("session", type=Path, help="the simulated session directory (with truth.toml)")
    p.add_argument("results", type=Path, metavar="RESULTS",
                   help="its calibration: results.json of fgcal calibrate, or the calibration output folder")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the numbers to FILE (JSON)")
    return p


def cmd_evaluate(args) -> int:
    results = args.results / "results.json" if args.results.is_dir() else args.results
    if args.json is not None:  # the output is checked before any work
        refuse_input_overlap(args.json, [args.session, results], "--json file")
        check_single_file_target(args.json, lambda head: EVALUATE_FORMAT.encode() in head, "evaluate JSON")
    res = read_results(results)
    session = read_session(args.session)
    result = truth_score.score(session, res, args.session)
    for line in truth_score.table_lines(result):
        print(printable(line))
    if args.json is not None:
        text = json.dumps({"format": EVALUATE_FORMAT, "session_dir": str(args.session), "results": str(results),
                           **result}, indent=1, allow_nan=False)
        with staged_file(args.json) as tmp:
            tmp.write_text(text + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return EXIT_OK
