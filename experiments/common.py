"""The skeleton every experiments script shares: paths, the argument parser, float64, atomic
JSON and markdown writes, markdown tables, figures and progress.

A script imports it first (``import common``: the script's folder is on ``sys.path`` when it
runs as ``python experiments/NAME.py``); importing it puts this checkout's root first on
``sys.path``, so that ``jaxslam``, ``tuning`` and the tests' references are this checkout's.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
CONFIGS = ROOT / "experiments" / "configs"
SHARED = ROOT.parent / "shared" / "data"

sys.path.insert(0, str(ROOT))

from jaxslam import xla_setup  # noqa: E402  (this checkout's; imports no JAX)

# the jaxslam command's XLA settings (none for a run-bound script), before JAX's backend starts
xla_setup.configure(job=Path(sys.argv[0]).stem)


def parser(doc: str | None, **kw):
    """An argument parser whose errors are one line (exit status 2) and whose help shows every
    option's default; ``doc`` (the script's docstring) keeps its layout."""
    from jaxslam.argtypes import HelpFormatter, Parser

    return Parser(description=doc, formatter_class=HelpFormatter, **kw)


def add_seed(ap, default: int = 0, help: str = "PRNG seed, 0 to 2**31 - 1") -> None:
    """``--seed`` in the range every jaxslam command accepts."""
    from jaxslam.argtypes import SEED

    ap.add_argument("--seed", type=SEED, default=default, help=help)


def add_out(ap, default: Path | str = RESULTS, help: str = "results folder") -> None:
    """``--out``, by default experiments/results."""
    ap.add_argument("--out", default=str(default), help=help)


def enable_x64() -> None:
    """Float64 in JAX (the library never sets it; the experiments compute in float64), and
    the persistent compilation cache of the command line (:mod:`jaxslam.compile_cache`)."""
    import jax

    from jaxslam import compile_cache

    jax.config.update("jax_enable_x64", True)
    compile_cache.enable()


def timed(fn, repeats: int) -> tuple[float, list[float], object]:
    """The median wall time of ``fn()`` over ``repeats`` calls, every time, the last result."""
    import statistics
    import time

    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, result


def write_json(path: Path | str, obj, indent: int | None = None) -> Path:
    """``obj`` as JSON into ``path`` (atomically: a reader never sees half a file; the parent
    folders are created)."""
    return write_text(path, json.dumps(obj, indent=indent))


def write_text(path: Path | str, text: str) -> Path:
    """``text`` into ``path`` atomically (markdown, reports); returns the path."""
    from jaxslam.logs import write_text_atomic

    write_text_atomic(path, text)
    return Path(path)


def prepare(path: Path | str, script: str) -> Path:
    """Check before any work that ``path`` can be written (its folders are created), or end
    with one line naming the problem."""
    from jaxslam import outputs

    try:
        outputs.prepare_output(path)
    except OSError as e:
        sys.exit(f"{script}: {e.filename}: {e.strerror}")
    return Path(path)


def md_table(header: str | Sequence[str], rows: Iterable[str | Sequence]) -> list[str]:
    """The lines of a markdown table: ``| a | b |``, ``|---|---|``, then one line a row. The
    header and each row are their cells (formatted by the caller), or one string of them
    already joined by `` | ``."""

    def cells(row) -> list[str]:
        return row.split(" | ") if isinstance(row, str) else [str(c) for c in row]

    def line(row) -> str:
        return "| " + " | ".join(cells(row)) + " |"

    return [line(header), "|" + "---|" * len(cells(header)), *(line(r) for r in rows)]


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (the figures are written, not shown)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path | str, dpi: float | None = None) -> None:
    """Lay ``fig`` out tightly, write it to ``path`` (at ``dpi``, else the figure's) and close
    it."""
    fig.tight_layout()
    if dpi is None:
        fig.savefig(path)
    else:
        fig.savefig(path, dpi=dpi)
    pyplot().close(fig)


def progress(script: str, what: str, total: float, unit: str = "missions"):
    """A progress report ``[script] what`` (a bar on a terminal, a line every few seconds
    otherwise, also while a long call blocks): use it as a context manager."""
    from jaxslam.progress import Progress

    return Progress(total, label=f"[{script}] {what}", unit=unit)
