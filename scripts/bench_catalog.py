#!/usr/bin/env python3
"""Time loading the bundled Hipparcos 2 catalog: parsing hip2.dat vs the cached copy.

    python scripts/bench_catalog.py [--repeats 5]

Each load runs in a fresh process (so that no in-memory cache helps), into a
fresh cache directory for the parse, and the median of the repeats is printed.
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile

PROBE = (
    "import time; t = time.perf_counter(); from factorgraph_cal.sky.catalog import load_hipparcos; "
    "c = load_hipparcos(); print(time.perf_counter() - t, len(c))"
)


def timed_load(cache_dir: str) -> float:
    out = subprocess.run([sys.executable, "-c", PROBE], env={"FGCAL_CACHE_DIR": cache_dir, "PATH": ""},
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    parse, cached = [], []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as d:
            parse.append(timed_load(d))  # empty cache: parses hip2.dat and writes the cache
            cached.append(timed_load(d))  # the cache written just before
    result = {"parse_and_cache_s": statistics.median(parse), "cached_load_s": statistics.median(cached),
              "repeats": args.repeats}
    print(json.dumps(result))
    print(f"first load (parse 32 MB hip2.dat + write cache): {result['parse_and_cache_s']:.3f} s median")
    print(f"cached load:                                     {result['cached_load_s']:.3f} s median "
          f"({'under' if result['cached_load_s'] < 1 else 'OVER'} the 1 s target)")


if __name__ == "__main__":
    main()
