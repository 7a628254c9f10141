#!/usr/bin/env python3
"""Benchmark (issue 27): `fgcal batch` on many nights — one worker against two, the local process pool and
Dask's LocalCluster — side by side in one run, medians of repeats.

    python scripts/bench_batch.py [--nights 20] [--repeats 3] [--workdir DIR] [--json FILE]

The nights are the paper preset (138 frames, three cameras, the sample's size) with seeds 1 … N, simulated
once into the work folder.  Each configuration is one `fgcal batch` process (wall clock, the process's
own start included); configurations alternate within each repeat so the machine's load falls on all alike.
The speed-up is the one-worker median over each two-worker median.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = {"local_1": ["--jobs", "1"], "local_2": ["--jobs", "2"], "dask_2": ["--jobs", "2", "--engine", "dask"]}


def nights(n: int, workdir: Path) -> list[Path]:
    out = []
    for seed in range(1, n + 1):
        d = workdir / f"night-{seed:02d}"
        if not (d / "session.toml").exists():
            subprocess.run([sys.executable, "-m", "factorgraph_cal", "simulate", str(d), "--preset", "paper",
                            "--seed", str(seed)], check=True, capture_output=True)
        out.append(d)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nights", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/fgcal-bench-batch"))
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    a.workdir.mkdir(parents=True, exist_ok=True)
    sessions = nights(a.nights, a.workdir)
    configs = a.configs.split(",")
    times = {c: [] for c in configs}
    for r in range(a.repeats):
        for c in configs:
            out = a.workdir / f"out-{c}"
            shutil.rmtree(out, ignore_errors=True)
            t = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "factorgraph_cal", "batch", *map(str, sessions), "-o", str(out),
                                "--quiet", *CONFIGS[c]], capture_output=True, text=True)
            times[c].append(time.perf_counter() - t)
            if p.returncode != 0:
                sys.exit(f"{c}: fgcal batch exit {p.returncode}: {p.stderr[-2000:]}")
            print(f"repeat {r + 1} {c}: {times[c][-1]:.1f} s", file=sys.stderr)
    med = {c: statistics.median(v) for c, v in times.items()}
    summary = {"nights": a.nights, "medians_s": med, "per_night_s": {c: v / a.nights for c, v in med.items()}}
    if "local_1" in med:
        summary["speed_up"] = {c: med["local_1"] / v for c, v in med.items() if c != "local_1"}
    print(json.dumps(summary, indent=1))
    if a.json:
        a.json.write_text(json.dumps({"times_s": times, **summary}, indent=1))


if __name__ == "__main__":
    main()
