"""Command line: ``jaxslam simulate``, ``convert``, ``run``, ``montecarlo`` and ``bench``, plus
the commands of installed plugins (``tune`` and ``fit-noise`` from ``tuning``). This module
only parses arguments and prints; :mod:`jaxslam.commands` does the work (through
:mod:`jaxslam.pipeline` and :mod:`jaxslam.writers`).

Bad input ends with one line on stderr (``jaxslam: error: ...``) and exit status 2; output
directories are written to a temporary sibling and renamed into place, so a failed run never
leaves a half-written result (see :mod:`jaxslam.outputs`: locations checked before any work,
only a command's own earlier outputs replaced, Ctrl-C and SIGTERM end it with one line).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from functools import partial

import jax

from jaxslam import argtypes, commands, compile_cache, outputs, parsers, xla_setup
from jaxslam import config as config_mod
from jaxslam.argtypes import CliError, Parser
from jaxslam.contracts import EXIT_MAP_FULL
from jaxslam.logs import LogFormatError

# Warnings go through logging to stderr (stdout carries the results, and can be piped).
logger = argtypes.logger


# ---------------------------------------------------------------------------------------------
# the commands: commands.X does the work, these print


def cmd_simulate(args) -> None:
    """``jaxslam simulate``: write a simulated mission log."""
    out, log = commands.simulate(args)
    print(
        f"wrote {out}: {args.scenario}, seed {args.seed}, {len(log.imu['t'])} IMU samples, "
        f"{len(log.sonar['t'])} sonar returns, {len(log.landmarks['id'])} landmarks, "
        f"{len(log.loops_gt['start'])} true loop event(s)"
        + (f", {len(log.fixes['t'])} position fixes" if log.fixes is not None else "")
    )


def cmd_convert(args) -> None:
    """``jaxslam convert``: a real dataset as a mission log."""
    out, log = commands.convert(args)
    parts = [f"{len(log.imu['t'])} IMU samples"]
    for field in ("compass", "dvl", "sonar", "fixes", "groundtruth", "loops_gt"):
        table = getattr(log, field)
        if table is not None:
            parts.append(f"{len(next(iter(table.values())))} {field} rows")
    print(f"wrote {out}: {log.name}, " + ", ".join(parts))
    dropped = log.meta.get("dropped_returns")
    if dropped:
        print(
            f"  dropped {dropped['other_robots']} detections of other robots and "
            f"{dropped['unknown_barcodes']} of unknown barcodes {dropped['unknown_barcode_values']}"
        )


def cmd_run(args) -> int:
    """``jaxslam run``: EKF-SLAM on logs; the exit status says whether the map was full."""
    from jaxslam.pipeline import run_warnings

    plan = commands.plan_run(args)
    map_full = []  # (output folder, returns lost to a full map)
    with commands.removed_if_left_empty(plan.out):
        for folder, report in commands.run(plan):
            slam, dr = report.get("slam", {}), report.get("dead_reckoning", {})
            line = f"{folder}: {report['steps']} steps, {report['landmarks']} landmarks"
            if slam:
                line += (
                    f", ATE {slam['ate_rmse']:.3f} m (dead reckoning {dr['ate_rmse']:.3f} m), "
                    f"final error {slam['final_error']:.3f} m"
                )
            if report.get("smoothed"):
                line += f", smoothed ATE {report['smoothed']['ate_rmse']:.3f} m"
            print(line, flush=True)
            for warning in run_warnings(report):
                logger.warning("%s: %s", folder, warning)
            if report["counts"]["landmark_overflow"]:
                map_full.append((folder, report["counts"]["landmark_overflow"]))
    for where, lost in map_full:  # after every output is in place
        logger.warning(
            "%s: %d sonar returns were LOST because the map was full (filter.n_max = %d; "
            "'map_full' in associations.csv): raise filter.n_max; exit status %d",
            where,
            lost,
            plan.cfg.filter.n_max,
            EXIT_MAP_FULL,
        )
    return EXIT_MAP_FULL if map_full else 0


def cmd_montecarlo(args) -> None:
    """``jaxslam montecarlo``: many simulated missions in one program, scored."""
    done = commands.montecarlo(args)
    if done is None:  # not the writing process of a multi-process run
        return
    out, result, summary = done
    ate = summary["metrics"]["ate"]["median"]
    dr = summary["metrics"]["dr_ate"]["median"]
    nees, loops = summary["nees"], summary["loops"]
    lo, hi = nees["bounds_95"]
    print(
        f"wrote {out}: {args.missions} missions of {args.scenario} in {result.seconds:.1f} s "
        f"(compile {result.compile_seconds:.1f} s); ATE median {ate:.3f} m "
        f"(dead reckoning {dr:.3f} m); average NEES {nees['average_over_time']:.2f} "
        f"(95% bounds {lo:.2f}-{hi:.2f}, {100 * nees['fraction_inside']:.0f}% of steps inside); "
        f"loops {loops['detections']} detected of {loops['events']} "
        f"events, precision {loops['precision']:.2f}, recall {loops['recall']:.2f}"
    )


# ---------------------------------------------------------------------------------------------
# bench


def cmd_bench(args) -> None:
    """``jaxslam bench``: time the filter (the arguments after ``--`` go to the benchmark)."""
    from jaxslam import benchmark

    forwarded = list(args.bench_args)
    if forwarded[:1] == ["--"]:
        forwarded = forwarded[1:]
    benchmark.main(forwarded, prog="jaxslam bench --")


# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxslam`` parser with every sub-command (plug-ins included; the arguments of
    each: :mod:`jaxslam.parsers`)."""
    from jaxslam import __version__

    p = Parser(prog="jaxslam", description="EKF-SLAM with loop-closure detection for AUVs (JAX).")
    p.add_argument("--version", action="version", version=f"jaxslam {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    parsers.add_simulate(sub, cmd_simulate)
    parsers.add_convert(sub, cmd_convert)
    parsers.add_run(sub, cmd_run)
    parsers.add_montecarlo(sub, cmd_montecarlo)
    parsers.add_bench(sub, cmd_bench)
    _register_plugins(sub)
    return p


def _register_plugins(sub) -> None:
    """Commands of other installed packages (group ``jaxslam.commands``, an entry point
    ``register(subparsers)``): ``tune`` and ``fit-noise`` come from ``tuning`` this way, so
    that ``jaxslam`` itself never imports it."""
    from importlib.metadata import entry_points

    for ep in entry_points(group="jaxslam.commands"):
        ep.load()(sub)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def main(argv=None) -> int:
    """The ``jaxslam`` command: its exit status (0, 2 for bad input, 128 + the signal number
    when SIGINT or SIGTERM ended it)."""
    outputs.safe_streams()  # paths that are not valid UTF-8 print escaped, never crash
    return outputs.run_interruptible(partial(_main, argv))


def _main(argv=None) -> int:
    argtypes.setup_logging()
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0), or a one-line usage error (2)
        return e.code if isinstance(e.code, int) else int(e.code is not None)
    xla_setup.configure(job=args.command)  # XLA's settings, before its backend starts
    compile_cache.enable()  # compiled programs kept on disk for the next command
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always", config_mod.DeprecatedKeyWarning)
            warnings.showwarning = argtypes.show_warning
            rc = args.func(args)
    except (LogFormatError, config_mod.ConfigError, CliError, FileExistsError) as e:
        print(f"jaxslam: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except MemoryError:
        print("jaxslam: error: out of memory (a smaller filter.n_max or m_max?)", file=sys.stderr)
        return 2
    except jax.errors.JaxRuntimeError as e:  # XLA's out of memory, on the host or a GPU
        if outputs.interrupted() is not None:  # a signal that surfaced as a JAX error
            raise outputs.Interrupted(outputs.interrupted()) from None
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        detail = _one_line(str(e).splitlines()[0])[:200]
        print(
            f"jaxslam: error: out of memory ({detail}); a smaller filter.n_max or m_max, or "
            "montecarlo --memory-gb / --chunk?",
            file=sys.stderr,
        )
        return 2
    except OSError as e:  # e.g. an output folder that cannot be created
        where = f"{e.filename}: " if e.filename else ""
        print(f"jaxslam: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception:
        if outputs.interrupted() is not None:  # a signal that surfaced as another error
            raise outputs.Interrupted(outputs.interrupted()) from None
        raise
    return rc or 0


if __name__ == "__main__":
    sys.exit(main())
