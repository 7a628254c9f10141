"""Run code of another checkout of this repository in a child process that imports *that* tree's
package, for the scripts comparing two commits (parity_commits.py, bench_commits.py).

Two ways a child would silently import this working tree instead: ``python -c`` puts the current
directory first on ``sys.path``, and the venv's editable install (``pip install -e``) adds a finder
that supplies any module the other tree lacks. The child therefore runs with ``PYTHONSAFEPATH=1``
(no current or script directory on the path), the tree first on ``PYTHONPATH``, and a
``sitecustomize`` that removes the editable finder; ``check_tree`` asserts where the package came from.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

_SITECUSTOMIZE = '''import sys
sys.meta_path[:] = [f for f in sys.meta_path if "__editable__" not in (getattr(f, "__module__", "") or "")]
'''


def tree_env(root: Path, scratch: Path) -> dict:
    """The environment of a child that must import the package of ``root`` (``scratch``: a directory
    for the sitecustomize that drops the editable finder)."""
    scratch.mkdir(parents=True, exist_ok=True)
    (scratch / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(scratch)]), PYTHONSAFEPATH="1")


def check_tree(root: Path, env: dict) -> None:
    """Fail unless a child with ``env`` imports factorgraph_cal from ``root``."""
    out = subprocess.run([sys.executable, "-c", "import factorgraph_cal; print(factorgraph_cal.__file__)"],
                         env=env, cwd=root, capture_output=True, text=True, check=True).stdout.strip()
    if not Path(out).resolve().is_relative_to(Path(root).resolve()):
        raise RuntimeError(f"a child meant to run {root} imported factorgraph_cal from {out}")
