"""XLA compiler settings of the processes jaxslam owns: the ``jaxslam`` command, the experiments
and the test suite (a library import never changes them).

On a CPU the filter is compile-bound for short runs and the test suite is almost all XLA
compiling. With ``--xla_cpu_use_fusion_emitters=false`` (XLA's established elemental emitters
instead of its newer fusion emitters: same operations and arithmetic) a filter program
compiled in about half the time (the forward program 3.45 -> 1.53 s, its gradient 13.9 -> 8.7
s) while a step ran slower with XLA's threads (34 -> 70 us at 24 slots, its gradient 307 ->
445 us; faster with one thread): ``paper.py --size demo`` went from 255 to 203 s, and the
run-bound jobs (:data:`RUNTIME_BOUND`: fit-noise) keep XLA's default (docs/speed.md,
experiments/xla_flags.py).

:func:`configure` adds the flag to ``XLA_FLAGS`` before JAX starts its CPU backend (XLA reads
the variable then, and aborts on a flag it does not know, so the flag is added only when the
installed XLA names it). It never overrides the user: a ``XLA_FLAGS`` that already sets the
flag is left as it is, and ``JAXSLAM_XLA_FLAGS=off`` leaves ``XLA_FLAGS`` untouched. The
flags go first: XLA ignores every flag after a word that is not one (the folk recipe
``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`` ends with such a word).
Does not import JAX.
"""

from __future__ import annotations

import importlib.util
import mmap
import os
import sys
from pathlib import Path

ENV = "JAXSLAM_XLA_FLAGS"
FLAGS = {"xla_cpu_use_fusion_emitters": "false"}
# Jobs whose time is the run, not the compile: the reverse-mode passes of fit-noise ran 45 %
# slower a step with the flag and XLA's threads (docs/speed.md); they keep XLA's default.
RUNTIME_BOUND = frozenset({"fit-noise", "fit_noise", "bias_fit"})
_LIBRARY_NAMES = ("libjax_common.so", "xla_extension.so", "libjax_common.dylib")


def _xla_libraries() -> list[Path]:
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.origin:
        return []
    folder = Path(spec.origin).parent
    found = [folder / name for name in _LIBRARY_NAMES if (folder / name).is_file()]
    return found or sorted(p for p in folder.glob("*.so") if p.stat().st_size > 10_000_000)


def xla_knows(flag: str) -> bool:
    """Whether the installed XLA names ``flag`` (its name appears in jaxlib's compiled library:
    an unknown flag in ``XLA_FLAGS`` would abort the process)."""
    needle = flag.encode()
    for path in _xla_libraries():
        try:
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(needle) >= 0:
                    return True
        except (OSError, ValueError):
            continue
    return False


def _backend_started() -> bool:
    bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(bridge, "_backends", None))


def configure(environ=None, job: str | None = None) -> list[str]:
    """Add :data:`FLAGS` to ``XLA_FLAGS`` in ``environ`` (default ``os.environ``) where the user
    has not set them and the installed XLA knows them; returns the flags added. Does nothing
    for a ``job`` (a command or experiment name) in :data:`RUNTIME_BOUND`, with
    ``JAXSLAM_XLA_FLAGS=off``, or once JAX's backend has started in this process (too late to
    take effect)."""
    env = os.environ if environ is None else environ
    if job in RUNTIME_BOUND or env.get(ENV, "").strip().lower() in ("off", "0", "none", "false"):
        return []
    if environ is None and _backend_started():
        return []
    current = env.get("XLA_FLAGS", "")
    added = [
        f"--{name}={value}"
        for name, value in FLAGS.items()
        if f"--{name}" not in current and xla_knows(name)
    ]
    if added:  # first: XLA stops reading at a word that is not a flag (``threads=1``)
        env["XLA_FLAGS"] = " ".join([*added, current.strip()]).strip()
    return added
