"""``fgcal batch`` and ``fgcal montecarlo``: many jobs, locally or on Dask."""

from __future__ import annotations

from pathlib import Path

from factorgraph_cal.analysis import montecarlo as mc
from factorgraph_cal.cli.calibrate import calibration_options
from factorgraph_cal.cli.common import EXIT_FAILURE, EXIT_OK, _say
from factorgraph_cal.io.atomic import refuse_input_overlap
from factorgraph_cal.runs import batch
from factorgraph_cal.simulation.simulate import load_config


def cmd_batch(args) -> int:
    """Calibrate many sessions, one job each, locally or on a Dask cluster."""
    say = _say(args)
    for sess in args.sessions:  # DIR/<session name>, replaced whole, against every session
        refuse_input_overlap(Path(args.output) / Path(sess).resolve().name, args.sessions, "batch output directory")
    # DIR itself is never replaced (only its DIR/<name>, batch.csv and the lock are written): it may hold
    # the sessions, but not be or lie inside one
    refuse_input_overlap(args.output, args.sessions, "batch output directory", replaced_whole=False)
    rows = batch.run_batch(args.sessions, args.output, calibration_options(args), engine=args.engine,
                           jobs=args.jobs, scheduler=args.scheduler, skip_done=args.skip_done, say=say)
    print(batch.table_text(rows), end="")
    print(f"wrote {args.output}/<session>/ and {args.output}/{batch.SUMMARY}")
    return EXIT_FAILURE if any(r.get("status") == "failed" for r in rows) else EXIT_OK


def cmd_montecarlo(args) -> int:
    """Simulate and calibrate many seeds: actual errors against predicted sigmas, NEES."""
    say = _say(args)
    cfg = load_config(args.preset, args.config)
    for a in args.set:
        mc.set_key(cfg, a)
    out = args.output or Path(f"montecarlo-{args.preset}")
    seeds = list(range(args.first_seed, args.first_seed + args.runs))
    label = (f"of preset {args.preset!r}" + (f" with {args.config}" if args.config else "")
             + (f" {' '.join(args.set)}" if args.set else "") + f", seeds {seeds[0]}–{seeds[-1]}")
    stats = mc.study(cfg, calibration_options(args), seeds, out, engine=args.engine, jobs=args.jobs,
                     scheduler=args.scheduler, skip_done=args.skip_done, say=say, label=label)
    print(f"montecarlo {label}")
    print(mc.table_text(stats), end="")
    for f in stats["failed"]:
        print(f"seed {f['seed']}: FAILED: {f['error']}")
    print(f"wrote {out}/montecarlo.csv, nees.csv, runs.csv, study.json, normalized_errors.png, nees.png, mapping.png")
    return EXIT_FAILURE if stats["failed"] else EXIT_OK
