"""What made an output: the package version and, when jaxslam runs from a git checkout, the
revision of its source tree (report.json and summary.json record both). Never fails: without
git, outside a checkout or on any error the revision is None."""

from __future__ import annotations

import subprocess
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1]  # the folder holding the jaxslam package


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(
            ["git", "-C", str(SOURCE), *args],
            capture_output=True,
            text=True,
            timeout=10,
            stdin=subprocess.DEVNULL,
        )
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def git_revision() -> dict | None:
    """``{"revision": HEAD, "dirty": bool}`` of the checkout jaxslam runs from, else None (an
    installed package, no git). ``dirty``: tracked files differ from HEAD."""
    if not (SOURCE / ".git").exists():  # a file in a worktree, a folder in a clone
        return None
    top = _git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != SOURCE:
        return None
    head = _git("rev-parse", "HEAD")
    if head is None:
        return None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"revision": head, "dirty": None if status is None else bool(status)}


def provenance() -> dict:
    """``{"version": jaxslam.__version__, "git": git_revision()}``."""
    import jaxslam

    return {"version": jaxslam.__version__, "git": git_revision()}
