"""Behaviour unchanged across a restructuring (issue 17): calibrate the same sessions with an old commit
and with this working tree, and compare rotations, intrinsics and covariances.

    python scripts/parity_commits.py --old REV [--seeds 11,12,13]

Sessions: data/sample-session (joint and sequential) and the paper preset with 2-minute positions and
1 % wrong ids (some duplicate ids among them) for each seed, simulated once by the new tree. ``REV``
is checked out into a temporary git worktree; each tree calibrates in its own process that imports
that tree's package (trees.py: not the current directory's, not the editable install's). Prints, per session, the largest difference of the rotations (rad), of
the intrinsics (relative), of the per-camera and joint covariances (relative to their largest entry).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from trees import check_tree, tree_env

REPO = Path(__file__).resolve().parent.parent

WORKER = r'''
import json, sys
from pathlib import Path
import numpy as np
try:
    from factorgraph_cal.estimation.calibrate import Options, calibrate
    from factorgraph_cal.io.session import read_session
except ImportError:  # the flat layout before issue 17
    from factorgraph_cal.calibrate import Options, calibrate
    from factorgraph_cal.session import read_session
out = {}
for name, d in json.loads(sys.argv[1]).items():
    s = read_session(d)
    for mode in (("joint", "sequential") if name == "sample" else ("joint",)):
        c = calibrate(s, Options(mode=mode))
        out[f"{name}-{mode}"] = {"R": [r.R_vf_cam.tolist() for r in c.cameras],
                                 "p": [r.intrinsics.tolist() for r in c.cameras],
                                 "cov": [r.covariance.tolist() for r in c.cameras],
                                 "joint": np.asarray(c.joint_covariance).tolist()}
Path(sys.argv[2]).write_text(json.dumps(out))
'''


def calibrations(root: Path, sessions: dict, out: Path) -> dict:
    env = tree_env(root, out.parent / f"site-{out.stem}")
    check_tree(root, env)
    subprocess.run([sys.executable, "-c", WORKER, json.dumps(sessions), str(out)], check=True, env=env, cwd=root,
                   stderr=subprocess.DEVNULL)
    return json.loads(out.read_text())


def rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-300)) if a.size else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True)
    ap.add_argument("--seeds", default="11,12,13")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from factorgraph_cal.simulation import simulate as sim

    with tempfile.TemporaryDirectory(prefix="fgcal-parity-") as tmp:
        tmp = Path(tmp)
        sessions = {"sample": str(REPO / "data" / "sample-session")}
        for seed in (int(s) for s in a.seeds.split(",")):
            cfg = sim.load_config("paper")
            for p in cfg["position"]:
                p["duration_s"] = 120.0
            cfg["noise"]["wrong_id_fraction"] = 0.01
            sessions[f"seed{seed}"] = str(sim.write_simulation(sim.simulate(cfg, seed=seed), tmp / f"s{seed}"))
        old = tmp / "old"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(old), a.old], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            A = calibrations(old, sessions, tmp / "old.json")
            B = calibrations(REPO, sessions, tmp / "new.json")
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(old)], check=False)
    print(f"{'session':<18}{'rotations rad':>15}{'intrinsics rel':>16}{'covariance rel':>16}{'joint rel':>11}"
          f"   (old = {a.old})")
    for k in A:
        dR = max(np.abs(np.array(x) - np.array(y)).max() for x, y in zip(A[k]["R"], B[k]["R"]))
        dp = max(rel(x, y) for x, y in zip(A[k]["p"], B[k]["p"]))
        dc = max(rel(x, y) for x, y in zip(A[k]["cov"], B[k]["cov"]))
        print(f"{k:<18}{dR:>15.2e}{dp:>16.2e}{dc:>16.2e}{rel(A[k]['joint'], B[k]['joint']):>11.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
