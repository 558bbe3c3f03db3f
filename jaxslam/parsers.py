"""The argument parsers of the ``jaxslam`` sub-commands: which arguments each command takes,
their types, defaults and help. Nothing here does work or prints; :mod:`jaxslam.cli` builds
the parser from these (``add_X(sub, handler)`` adds command X with ``handler`` as its
``func``) and runs the handler.
"""

from __future__ import annotations

import argparse
import json
import textwrap

from jaxslam import config as config_mod
from jaxslam import sim
from jaxslam.argtypes import SEED, HelpFormatter, count, finite_float
from jaxslam.contracts import EXIT_MAP_FULL

_EPILOG_EXIT = (
    textwrap.fill(
        "exit status: 0 done; 2 bad input (one line on stderr, nothing written); "
        f"{EXIT_MAP_FULL} done, all outputs written, but returns were lost because the map was "
        "full (all filter.n_max slots used; 'map_full' in associations.csv): raise filter.n_max",
        78,
    )
    + "\n\n"
)

_EPILOG_CONFIG = (
    "CONFIG is a JSON file; these are the defaults (SI units, radians; process sigmas per "
    "sqrt(s)); a 'sim' section takes the simulator settings:\n"
) + json.dumps({k: v for k, v in config_mod.DEFAULTS.items() if k != "sim"}, indent=1)

_POSITIVE = finite_float(0, lo_open=True)
_FMT = HelpFormatter


def add_simulate(sub, handler) -> None:
    """``jaxslam simulate``."""
    s = sub.add_parser(
        "simulate", help="simulate a mission and write its log", formatter_class=_FMT
    )
    s.add_argument(
        "--scenario", default="one_loop", choices=sim.SCENARIOS, help="mission to simulate"
    )
    s.add_argument("--seed", type=SEED, default=0, help="PRNG seed, 0 to 2**31 - 1")
    s.add_argument("--out", required=True, help="mission log directory to write")
    s.add_argument("--realistic", action="store_true", help="compass bias and DVL scale error")
    s.add_argument("--config", default=None, help="JSON config (its 'sim' section is used)")
    s.set_defaults(func=handler)


def add_convert(sub, handler) -> None:
    """``jaxslam convert mrclam`` and ``jaxslam convert stpere``."""
    cv = sub.add_parser(
        "convert", help="convert a real dataset to a mission log", formatter_class=HelpFormatter
    )
    kinds = cv.add_subparsers(dest="dataset", required=True)
    fmt = _FMT
    m = kinds.add_parser("mrclam", help="a UTIAS MRCLAM robot", formatter_class=fmt)
    m.add_argument("dataset_dir", metavar="DATASET_DIR", help="folder of RobotN_*.dat files")
    m.add_argument("--robot", type=count(1), required=True, help="robot number N")
    m.add_argument("--out", required=True, help="mission log directory to write")
    m.add_argument(
        "--accel",
        default="difference",
        choices=("difference", "zero"),
        help="IMU surge acceleration: forward difference of the odometry speed, or zero",
    )
    m.add_argument("--r-gt", type=_POSITIVE, default=None, help="loop truth radius [m] (auto)")
    m.add_argument(
        "--l-min", type=_POSITIVE, default=None, help="loop truth path length [m] (auto)"
    )
    m.set_defaults(func=handler)
    s = kinds.add_parser("stpere", help="the Sant Pere Pescador marina logs", formatter_class=fmt)
    s.add_argument("log_dir", metavar="LOG_DIR_IN", help="folder of *_DVL/_MTI/_DGPS.log")
    s.add_argument("--out", required=True, help="mission log directory to write")
    s.add_argument("--prefix", default=None, help="file prefix when the folder holds several")
    s.add_argument(
        "--mti-yaw-offset", type=finite_float(), default=-86.0, help="heading = yaw + this [deg]"
    )
    s.add_argument("--dvl-yaw", type=finite_float(), default=60.0, help="DVL mounting yaw [deg]")
    s.add_argument("--dvl-roll", type=finite_float(), default=180.0, help="DVL mounting roll [deg]")
    s.add_argument(
        "--dgps-fixes",
        type=finite_float(0.0),
        default=None,
        metavar="SECONDS",
        help="write the DGPS fixes of the log's first SECONDS as fixes.csv (default: none)",
    )
    s.add_argument(
        "--dgps-std", type=_POSITIVE, default=1.0, help="std of each DGPS fix [m] (--dgps-fixes)"
    )
    s.set_defaults(func=handler)


def add_run(sub, handler) -> None:
    """``jaxslam run``."""
    r = sub.add_parser(
        "run",
        help="run EKF-SLAM on mission logs",
        epilog=_EPILOG_EXIT + _EPILOG_CONFIG,
        formatter_class=HelpFormatter,
    )
    r.add_argument("logs", nargs="+", metavar="LOG_DIR", help="mission log directories")
    r.add_argument("--out", required=True, help="output directory (one folder per log)")
    r.add_argument("--config", default=None, help="JSON config; defaults shown below")
    r.add_argument(
        "--force",
        action="store_true",
        help="replace outputs in OUT made with another config (refused otherwise)",
    )
    r.add_argument(
        "--smooth",
        action="store_true",
        help="also write trajectory_smoothed.tum: each pose given the whole log (a "
        "localization pass against the final map, then a Rauch-Tung-Striebel pass)",
    )
    r.set_defaults(func=handler)


def add_montecarlo(sub, handler) -> None:
    """``jaxslam montecarlo``."""
    mc = sub.add_parser(
        "montecarlo",
        help="simulate, filter and score many missions in one batched program",
        formatter_class=HelpFormatter,
    )
    mc.add_argument("--scenario", default="one_loop", choices=sim.SCENARIOS, help="mission")
    mc.add_argument("--missions", type=count(1), default=64, help="number of missions B")
    mc.add_argument(
        "--seed", type=SEED, default=0, help="mission i uses fold_in(key(seed), i); 0 to 2**31 - 1"
    )
    mc.add_argument("--realistic", action="store_true", help="compass bias and DVL scale error")
    mc.add_argument("--config", default=None, help="JSON config (noise, filter, sim sections)")
    mc.add_argument(
        "--devices", type=count(1), default=None, help="shard missions over this many devices"
    )
    mc.add_argument(
        "--memory-gb", type=_POSITIVE, default=2.0, help="memory budget of one chunk [GiB]"
    )
    mc.add_argument(
        "--chunk",
        type=count(1),
        default=None,
        help="missions per chunk (default: from --memory-gb)",
    )
    mc.add_argument("--no-compass", action="store_true", help="drop every compass reading")
    mc.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run from its checkpoint (.OUT.checkpoint.npz beside OUT)",
    )
    mc.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run, cluster detected by jax.distributed (SLURM, Open MPI)",
    )
    mc.add_argument("--coordinator", default=None, help="host:port of process 0 (explicit setup)")
    mc.add_argument("--num-processes", type=count(1), default=None, help="processes in the run")
    mc.add_argument("--process-id", type=count(0), default=None, help="this process's id")
    mc.add_argument("--out", required=True, help="output directory")
    mc.add_argument(
        "--force",
        action="store_true",
        help="replace an output in OUT made with other settings (refused otherwise)",
    )
    mc.set_defaults(func=handler)


def add_bench(sub, handler) -> None:
    """``jaxslam bench``."""
    b = sub.add_parser(
        "bench",
        help="time jaxslam against its floor (options after --; peers: experiments/bench.py)",
        formatter_class=HelpFormatter,
    )
    b.add_argument("bench_args", nargs=argparse.REMAINDER, help="e.g. -- --full --repeats 5")
    b.set_defaults(func=handler)
