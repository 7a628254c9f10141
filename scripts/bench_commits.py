"""Two commits side by side in one run (issue 17: a restructuring must not cost time).

    python scripts/bench_commits.py --old REV [--new REV] [--sizes 600,5000] [--repeats 3] [--methods ours_end_to_end,ours_solve]
    python scripts/bench_commits.py --old REV --session data/sample-session [--repeats 7]

With ``--session DIR`` each repeat times ``calibrate(session, Options())`` of each tree on that session
instead (the session read untimed; the default options of each tree: robust loss, image motion, noise by
brightness, and in the new tree whatever the default adds, e.g. the verdict), alternating old/new.

``REV`` is checked out into a temporary git worktree; each repeat runs ``scripts/bench.py`` of the
old tree and of this working tree (each importing its own package, trees.py; alternating
old/new so that the machine's load drifts over both alike), one repeat each time; the table gives
the medians per size and method and the new/old ratio. Sessions are simulated once per tree.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from trees import check_tree, tree_env

REPO = Path(__file__).resolve().parent.parent


def run_bench(root: Path, sizes: str, methods: str, workdir: Path) -> list[dict]:
    out = workdir / "rows.json"
    env = tree_env(root, workdir / "site")
    check_tree(root, env)
    subprocess.run([sys.executable, str(root / "scripts" / "bench.py"), "--sizes", sizes, "--methods", methods,
                    "--repeats", "1", "--workdir", str(workdir), "--json", str(out)], check=True, env=env, cwd=root,
                   stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


_CALIBRATE = """
import json, sys, time, warnings
from factorgraph_cal.io.session import read_session
from factorgraph_cal.estimation import calibrate as cal
warnings.simplefilter("ignore")
s = read_session(sys.argv[1])
t = time.perf_counter()
cal.calibrate(s, cal.Options())
print(json.dumps({"seconds": time.perf_counter() - t}))
"""


def run_calibrate(root: Path, session: Path, workdir: Path) -> float:
    env = tree_env(root, workdir / "site")
    check_tree(root, env)
    out = subprocess.run([sys.executable, "-c", _CALIBRATE, str(session.resolve())], check=True, env=env, cwd=root,
                         capture_output=True, text=True).stdout
    return float(json.loads(out.strip().splitlines()[-1])["seconds"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="the commit to compare with (e.g. a512f67)")
    ap.add_argument("--new", help="the commit to measure (default: this working tree; give one when the tree "
                                  "may change during the run)")
    ap.add_argument("--sizes", default="600,5000")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--methods", default="ours_end_to_end,ours_solve")
    ap.add_argument("--session", help="time calibrate(session, Options()) of each tree on this session instead")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fgcal-bench-commits-") as tmp:
        tmp = Path(tmp)
        old, new = tmp / "old", (tmp / "new" if a.new else REPO)
        for path, rev in ((old, a.old), (new, a.new)):
            if rev:
                subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), rev], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            times: dict = {}
            for r in range(a.repeats):
                for label, root in (("old", old), ("new", new)):
                    if a.session:
                        times.setdefault(("calibrate", 0, label), []).append(
                            run_calibrate(root, Path(a.session), tmp / f"work-{label}"))
                        continue
                    for row in run_bench(root, a.sizes, a.methods, tmp / f"work-{label}"):
                        if row.get("seconds") is not None:
                            times.setdefault((row["method"], row["n_frames"], label), []).append(row["seconds"])
                print(f"repeat {r + 1}/{a.repeats} done", file=sys.stderr, flush=True)
        finally:
            for path, rev in ((old, a.old), (new, a.new)):
                if rev:
                    subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(path)], check=False)
    print(f"{'method':<18}{'frames':>7}{'old s':>10}{'new s':>10}{'new/old':>9}   (medians of {a.repeats}; old = {a.old}, new = {a.new or 'working tree'})")
    if a.session:
        o, w = times[("calibrate", 0, "old")], times[("calibrate", 0, "new")]
        mo, mw = statistics.median(o), statistics.median(w)
        print(f"{'calibrate':<18}{a.session:>7}{mo:>10.3f}{mw:>10.3f}{mw / mo:>9.3f}")
        return 0
    for method in a.methods.split(","):
        for n in [int(s) for s in a.sizes.split(",")]:
            o, w = times.get((method, n, "old")), times.get((method, n, "new"))
            if o and w:
                mo, mw = statistics.median(o), statistics.median(w)
                print(f"{method:<18}{n:>7}{mo:>10.3f}{mw:>10.3f}{mw / mo:>9.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
