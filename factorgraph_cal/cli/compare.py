"""``fgcal compare RESULTS_A RESULTS_B [RESULTS_C …]``: has the unit changed? (analysis/compare.py)

Reads calibrations (a results.json, a calibration output folder, or an ``fgcal batch`` output folder:
all its nights), refuses those of other cameras (one line, exit 2), and writes ``DIR/compare.json``,
``DIR/compare.html`` (and ``DIR/trend.csv`` for three or more) as an fgcal output of its own kind
(io/outputs.OutputDir: claimed before any work, committed whole). Exit 0 whether or not the unit
changed; ``--fail-on-change`` exits 1 when it did.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from factorgraph_cal.analysis import compare as cmp
from factorgraph_cal.cli.common import EXIT_FAILURE, EXIT_OK, _kept_note, _say, printable
from factorgraph_cal.inspection import compare_report
from factorgraph_cal.io.atomic import refuse_input_overlap
from factorgraph_cal.io.outputs import OutputDir


def _level(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 < v <= 0.5:
        raise argparse.ArgumentTypeError(f"expected a level in (0, 0.5], got {text!r}")
    return v


def add_compare_parser(sub) -> argparse.ArgumentParser:
    """``fgcal compare`` (cli/main.py registers it with this)."""
    p = sub.add_parser("compare", help="has the unit changed? calibrations of one unit side by side",
                       description="Compare calibrations of one unit (before and after a transport, a vibration test, "
                                   "a repair; or nights apart): per camera the raster → VF mapping's difference over "
                                   "the sensor with the common rotation removed, its χ² against the covariance both "
                                   "calibrations predict for it, the turn, the rotation and intrinsics differences; "
                                   "with three or more, the trend against the first night and one test of stability. "
                                   "Writes DIR/compare.json, DIR/compare.html (and DIR/trend.csv). Exit 0 whether or "
                                   "not something changed (see --fail-on-change).")
    p.set_defaults(func=cmd_compare)
    p.add_argument("inputs", type=Path, nargs="+", metavar="RESULTS",
                   help="a results.json of fgcal calibrate, its output folder, or an fgcal batch output folder (all "
                        "its calibrated nights, by time); the first is A, the baseline")
    p.add_argument("-o", "--output", type=Path, metavar="DIR",
                   help="output directory (default: compare-<A>-<B> beside the first input)")
    p.add_argument("--fail-on-change", action="store_true",
                   help="exit 1 when the unit changed (for scripts and a production line's checks)")
    p.add_argument("--level", type=_level, default=cmp.ALPHA, metavar="ALPHA",
                   help=f"a camera changed where its test's p < ALPHA / the number of cameras (Bonferroni; default "
                        f"{cmp.ALPHA:g})")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    return p


def cmd_compare(args) -> int:
    say = _say(args)
    nights = cmp.load_inputs(args.inputs)  # every input read and validated first: a bad one is one line
    if len(nights) < 2:
        raise cmp.CompareError(f"{args.inputs[0]}: 1 calibration; fgcal compare needs two or more (results.json, "
                               "calibration output folders, or a batch folder of several nights)")
    cmp.check_same_unit(nights)
    out = args.output or cmp.default_output(args.inputs[0], nights)
    refuse_input_overlap(out, list(args.inputs) + [n.path.parent for n in nights], "compare output")
    names = [cmp.COMPARE_JSON, cmp.COMPARE_HTML] + ([cmp.TREND_CSV] if len(nights) >= 3 else [])
    with OutputDir(out, cmp.OUTPUT_KIND, names=names, say=say) as od:  # claimed before the work
        say(f"comparing {len(nights)} calibrations of cameras {', '.join(c['id'] for c in nights[0].res['cameras'])}")
        result = cmp.compare(nights, args.level)
        od.write(cmp.COMPARE_JSON, json.dumps(cmp.public(result), indent=1, allow_nan=False) + "\n")
        od.write(cmp.COMPARE_HTML, compare_report.build_html(result, say))
        if len(nights) >= 3:
            od.write(cmp.TREND_CSV, cmp.trend_csv(result))
        od.commit()
        _kept_note(od, say)
    for line in cmp.table_lines(result):
        print(printable(line))
    print(f"wrote {out}/{', '.join(names)}")
    return EXIT_FAILURE if args.fail_on_change and result["changed"] else EXIT_OK
