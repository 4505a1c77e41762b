"""What produced a result: the git commit and the versions of the packages that shape it."""

from __future__ import annotations

import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

#: Packages whose versions are recorded beside every trained agent and leaderboard.
PACKAGES = (
    "cspr-gym",
    "numpy",
    "scipy",
    "numba",
    "gymnasium",
    "qpsolvers",
    "daqp",
    "stable-baselines3",
    "torch",
)


def git_commit() -> str:
    """``git rev-parse HEAD`` of the repository, with ``-dirty`` if there are local changes; "unknown" outside git."""
    root = Path(__file__).resolve().parent.parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = ["git", "status", "--porcelain", "--untracked-files=no"]
        dirty = subprocess.run(status, cwd=root, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def package_versions() -> dict[str, str]:
    """Versions of Python, the platform and :data:`PACKAGES` ("not installed" where absent)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out
