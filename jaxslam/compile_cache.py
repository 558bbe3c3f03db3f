"""JAX's persistent compilation cache for the command line, the experiments and the tests.

A filter program takes seconds to compile (about 4 s for a 2-core CPU at any capacity) and the
same program is compiled again by every command that runs it: with the cache on disk, a second
``jaxslam run`` (or each capacity rung after its first use, see :mod:`jaxslam.capacity`) loads
it in well under a second. The cache is keyed by the program, the JAX version and the
machine, so a stale entry is never used.

Importing jaxslam never turns it on (that would change JAX's global configuration): the
``jaxslam`` command does, and a library user may call :func:`enable`. ``JAXSLAM_CACHE_DIR``
names the folder (default ``$XDG_CACHE_HOME/jaxslam/xla``, else ``~/.cache/jaxslam/xla``);
``JAXSLAM_CACHE_DIR=off`` (or empty) leaves the cache off; JAX's own
``JAX_COMPILATION_CACHE_DIR``, when set, is left to decide.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "JAXSLAM_CACHE_DIR"
MIN_COMPILE_SECONDS = 0.5  # programs that compile faster than this are not worth a file


def default_dir() -> Path:
    """The cache folder when ``JAXSLAM_CACHE_DIR`` is not set."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxslam" / "xla"


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on in ``path`` (default: ``JAXSLAM_CACHE_DIR``,
    else :func:`default_dir`); returns the folder, or None when it is off or the folder
    cannot be created (a run never fails because of its cache)."""
    if path is None and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])  # JAX's own setting: as it is
    if path is None:
        setting = os.environ.get(ENV)
        if setting is not None and setting.strip().lower() in ("", "off", "0", "none"):
            return None
        path = setting or default_dir()
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return folder
