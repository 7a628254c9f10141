"""The inspection outputs of a calibration run (issue 8), staged so they appear with OUT or not at all:
``residuals.csv`` (what ``fgcal report`` needs beyond results.json), ``report.html`` and the rerun
recording of ``--rrd``.

A recording inside OUT is written to a temporary file beside OUT and moved in with the other
outputs (results.write_outputs); one elsewhere is written to a temporary file beside its target and
renamed only after OUT is in place.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class InspectionOutputs:
    files: dict = field(default_factory=dict)  # name in OUT → text, or the Path of a finished file
    external: list = field(default_factory=list)  # (staged temporary Path, final Path)

    def commit(self) -> None:
        """After OUT is in place: rename the recordings that live outside it."""
        for tmp, final in self.external:
            os.replace(tmp, final)

    def discard(self) -> None:
        """Remove whatever staged file was not moved (after a failure; harmless after success)."""
        for p in [v for v in self.files.values() if isinstance(v, Path)] + [t for t, _ in self.external]:
            p.unlink(missing_ok=True)


def _staged_beside(target: Path) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    return Path(name)


def outputs(session, cal, results_json: str, out, report: bool = True, rrd=None, say=None) -> InspectionOutputs:
    """Compute the inspection outputs of ``cal`` (a Calibration of ``session``) for output directory ``out``."""
    from factorgraph_cal import report as rp
    from factorgraph_cal import viz
    from factorgraph_cal.residuals import RESIDUALS_FILE, residual_table

    say = say or (lambda m: None)
    say("residuals of every identified star")
    table = residual_table(session, cal)
    result = InspectionOutputs({RESIDUALS_FILE: table.to_csv()})
    res = json.loads(results_json)  # the report shows what results.json says
    if report:
        say("report.html")
        result.files[rp.REPORT_FILE] = rp.build_html(res, table, say=say)
    if rrd is not None:
        rrd = Path(rrd)
        inside = rrd.resolve().parent == Path(out).resolve()
        tmp = _staged_beside(Path(out).resolve() if inside else rrd.resolve())
        try:
            viz.record(tmp, res, table, session, say=say)
            from factorgraph_cal.atomic import _umask

            tmp.chmod(0o666 & ~_umask())  # as the other outputs (mkstemp makes it private)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        if inside:
            result.files[rrd.name] = tmp
        else:
            result.external.append((tmp, rrd))
    return result
