"""What the sub-commands of ``jaxslam`` do, below the argument parsing and the printing of
:mod:`jaxslam.cli`: check the output locations before any work, load the config once (a typed
:class:`jaxslam.config.Config`), call the pipeline (:mod:`jaxslam.pipeline`) and the writers
(:mod:`jaxslam.writers`), each output written to a temporary sibling and renamed into place.
Each function takes the parsed arguments and returns what the command line prints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from jaxslam import config as config_mod
from jaxslam import outputs
from jaxslam.argtypes import CliError
from jaxslam.config import Config

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
# Longest output folder name (bytes): its temporary siblings '.NAME.XXXXXXXX' and
# '.NAME.old.PID' must stay under the file system's 255-byte limit on one name.
MAX_NAME = 200


def safe_name(name: str, fallback: str) -> str:
    """A folder name that stays inside the output directory (``fallback`` if ``name`` is not)
    and is at most :data:`MAX_NAME` characters (a longer one is cut, with a digest of the
    whole name appended so that different long names stay apart)."""
    usable = [c for c in (name, fallback) if _SAFE_NAME.fullmatch(c) and ".." not in c]
    for candidate in usable:
        if len(candidate) <= MAX_NAME:
            return candidate
    if usable:
        digest = hashlib.sha256(usable[0].encode()).hexdigest()[:12]
        return f"{usable[0][: MAX_NAME - 13].rstrip('.')}-{digest}"
    raise CliError(f"cannot derive a safe output folder name from {name!r} or {fallback!r}")


def check_target(target: Path, marker: str, what: str) -> None:
    """Refuse to write over anything but an earlier output of the same kind (``marker`` file)."""
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise CliError(f"{target}: exists and is not a directory")
    if target.is_dir() and any(target.iterdir()) and not (target / marker).is_file():
        raise CliError(
            f"{target}: exists and is not an earlier {what} (no {marker}); "
            "choose another --out or remove it"
        )
    outputs.prepare_output(target)  # parents created and writable before the work, not after


def _provenance() -> dict:
    from jaxslam.provenance import provenance

    return provenance()


def _same_json(a, b) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _canonical_config(old):
    """An earlier output's config in today's form (its deprecated noise names replaced), or
    itself when it does not load."""
    try:
        return config_mod.merge(old, warn=False).to_dict()
    except (config_mod.ConfigError, TypeError, ValueError):
        return old


def check_same_config(target: Path, record: str, expected: dict, force: bool) -> None:
    """Refuse to replace an earlier output (``target/record``, a JSON file) that was made with
    other settings than ``expected`` (the keys it must hold, e.g. ``{"config": cfg}``), unless
    ``force``: a parameter sweep into one --out must not overwrite its own results."""
    path = target / record
    if force or not path.is_file():
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        old = None
    if isinstance(old, dict) and isinstance(old.get("config"), dict):
        old = {**old, "config": _canonical_config(old["config"])}
    same = isinstance(old, dict) and all(
        k in old and _same_json(old[k], v) for k, v in expected.items()
    )
    if not same:
        what = ", ".join(expected)
        raise CliError(
            f"{target}: holds an output made with another {what} (see its {record}); pass "
            "--force to replace it, or choose another --out"
        )


def check_memory(need: int, what: str, hint: str) -> None:
    """Refuse, before compiling, a run whose estimated memory ``need`` exceeds what there is."""
    from jaxslam import memory

    have = memory.available_bytes()
    if have is not None and need > have:
        raise CliError(
            f"{what} needs about {memory.gigabytes(need)} (the covariance has (5 + 2 n_max)^2 "
            f"entries), more than the {memory.gigabytes(have)} of memory available; {hint}"
        )


def _enable_x64(cfg: Config) -> None:
    import jax

    if cfg.filter.dtype == "float64":
        jax.config.update("jax_enable_x64", True)


# ---------------------------------------------------------------------------------------------
# simulate and convert


def simulate(args):
    """``jaxslam simulate``: the log written to ``args.out``; returns ``(out, log)``."""
    import jax

    from jaxslam import logs, pipeline, sim

    cfg = config_mod.load(args.config)
    out = Path(args.out)
    outputs.check_replaceable_dir(out, "jaxslam simulate")
    outputs.prepare_output(out)
    jax.config.update("jax_enable_x64", True)  # logs are float64 text
    sc = cfg.sim_config(realistic=args.realistic or cfg.sim.realistic)
    mission = sim.simulate_jit(jax.random.key(args.seed), args.scenario, sc)
    log = pipeline.mission_to_log(mission, args.scenario, args.seed, sc)
    logs.write_log(out, log, overwrite=True, marker="jaxslam simulate")
    return out, log


def convert(args):
    """``jaxslam convert``: the converted log written to ``args.out``; returns ``(out, log)``."""
    from jaxslam import convert, logs

    out = Path(args.out)
    command = f"jaxslam convert {args.dataset}"
    outputs.check_replaceable_dir(out, command)
    outputs.prepare_output(out)
    if args.dataset == "mrclam":
        if args.robot < 1:
            raise CliError(f"--robot must be a robot number >= 1, got {args.robot}")
        log = convert.convert_mrclam(
            args.dataset_dir, args.robot, accel=args.accel, r_gt=args.r_gt, l_min=args.l_min
        )
    else:
        log = convert.convert_stpere(
            args.log_dir,
            prefix=args.prefix,
            mti_yaw_offset_deg=args.mti_yaw_offset,
            dvl_yaw_deg=args.dvl_yaw,
            dvl_roll_deg=args.dvl_roll,
            dgps_fixes=args.dgps_fixes,
            dgps_std=args.dgps_std,
        )
    logs.write_log(out, log, overwrite=True, marker=command)
    return out, log


# ---------------------------------------------------------------------------------------------
# run


@dataclasses.dataclass
class RunPlan:
    """A checked ``jaxslam run``: the config, the logs and where each one's outputs go."""

    cfg: Config
    logs: list
    out: Path
    names: list[str]
    force: bool
    smooth: bool = False  # also the smoothed track (trajectory_smoothed.tum)


def plan_run(args) -> RunPlan:
    """Load the config and the logs, name each log's output folder (all before any work)."""
    from jaxslam.logs import read_log

    cfg = config_mod.load(args.config)
    logs = [read_log(p) for p in args.logs]
    folders = [Path(p).resolve().name for p in args.logs]
    names = [safe_name(log.name, f) for log, f in zip(logs, folders, strict=True)]
    if len(set(names)) != len(names):
        names = [safe_name(f, f) for f in folders]
    if len(set(names)) != len(names):
        raise CliError("logs share a name; give each log its own directory name")
    if cfg.association.method == "known":
        for p, log in zip(args.logs, logs, strict=True):
            if log.sonar is not None and len(log.sonar["t"]) and "landmark_id" not in log.sonar:
                raise CliError(
                    f"{Path(p) / 'sonar.csv'}: association 'known' needs a landmark_id column"
                )
    return RunPlan(cfg, logs, Path(args.out), names, args.force, getattr(args, "smooth", False))


@contextmanager
def removed_if_left_empty(folder: Path):
    """An output folder this command creates is removed again if the command fails before
    writing anything into it: an error leaves no trace."""
    existed = folder.exists()
    try:
        yield
    except BaseException:
        if not existed and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
        raise


def run(plan: RunPlan) -> Iterator[tuple[Path, dict]]:
    """Filter every log of ``plan`` (one batched call) and write each one's outputs; yields
    ``(folder, report)`` as each folder is in place."""
    from jaxslam import memory, pipeline, writers
    from jaxslam.progress import Progress

    cfg, logs, out = plan.cfg, plan.logs, plan.out
    for name in plan.names:  # before the (possibly long) run, not after
        check_target(out / name, "report.json", "jaxslam run output")
        check_same_config(out / name, "report.json", {"config": cfg.to_dict()}, plan.force)
    _enable_x64(cfg)
    f = cfg.filter
    shapes = [memory.log_shape(log, f.dt, f.m_max) for log in logs]
    steps, m = max(s for s, _ in shapes), max(k for _, k in shapes)
    check_memory(
        memory.run_bytes(len(logs), steps, m, f.n_max, f.itemsize),
        f"filter.n_max = {f.n_max} ({f.dtype}, {len(logs)} log(s) of up to {steps} steps)",
        "lower filter.n_max, or run fewer logs at once",
    )
    label = f"run ({len(logs)} logs)" if len(logs) > 1 else "run"
    progress = Progress(0, label=label, unit="steps")
    try:
        results = pipeline.run_logs(logs, cfg, progress=progress, smooth=plan.smooth)
    except BaseException:
        progress.abandon()  # stop the ticker, end the bar's line
        raise
    progress.close()
    for name, result in zip(plan.names, results, strict=True):
        analysed = pipeline.analyse(result, cfg)
        with outputs.atomic_directory(out / name) as tmp:
            report = writers.write_run(tmp, analysed, _provenance())
        yield out / name, report


# ---------------------------------------------------------------------------------------------
# montecarlo


def _start_devices(args) -> bool:
    """The devices of ``jaxslam montecarlo``, asked for before the backend starts: host (CPU)
    devices for ``--devices``, or the distributed runtime. Returns whether the run is
    distributed."""
    import jax

    distributed = args.distributed or args.coordinator is not None
    if args.devices is not None:
        if args.devices < 1:
            raise CliError("--devices must be at least 1")
        if not distributed:
            jax.config.update("jax_num_cpu_devices", args.devices)
    if distributed:
        if args.coordinator is not None and (args.num_processes is None or args.process_id is None):
            raise CliError("--coordinator needs --num-processes and --process-id")
        from jaxslam import montecarlo

        montecarlo.init_distributed(args.coordinator, args.num_processes, args.process_id)
    return distributed


def montecarlo(args):
    """``jaxslam montecarlo``: returns ``(out, result, summary)``, or None in a process of a
    multi-process run other than process 0 (which writes the results)."""
    import jax

    cfg = config_mod.load(args.config)
    if args.missions < 1:
        raise CliError("--missions must be at least 1")
    distributed = _start_devices(args)
    from jaxslam import montecarlo, writers

    _enable_x64(cfg)
    if args.devices is not None and args.devices > len(jax.devices()):
        raise CliError(f"--devices {args.devices}: only {len(jax.devices())} devices available")
    sc = cfg.sim_config(realistic=args.realistic or cfg.sim.realistic)
    if cfg.filter.m_max is not None:
        sc = sc.replace(m_max=cfg.filter.m_max)
    n_max = cfg.filter.n_max
    check_memory(  # one mission at least must fit (--memory-gb sizes the chunks)
        montecarlo.bytes_per_mission(args.scenario, sc, n_max, cfg.filter.itemsize),
        f"one mission of {args.scenario} with filter.n_max = {n_max} ({cfg.filter.dtype})",
        "lower filter.n_max",
    )
    out = outputs.absolute(args.out)  # `--out .` has a name and a parent for the checkpoint
    writer = jax.process_index() == 0  # in a multi-process run, process 0 writes the results
    identity = {
        "config": cfg.to_dict(),
        "scenario": args.scenario,
        "missions": args.missions,
        "seed": args.seed,
        "realistic": bool(sc.realistic),
        "compass": not args.no_compass,
    }
    if writer:
        check_target(out, "summary.json", "jaxslam montecarlo output")
        check_same_config(out, "summary.json", identity, args.force)
    if args.chunk is not None and args.chunk < 1:
        raise CliError("--chunk must be at least 1")
    devices = args.devices if args.devices is not None else (None if distributed else 1)
    # Progress is saved after every chunk; an interrupted run continues with --resume.
    checkpoint = out.with_name(f".{out.name}.checkpoint.npz")
    if checkpoint.exists() and not args.resume:
        raise CliError(
            f"{checkpoint}: an interrupted run left this checkpoint; pass --resume to continue "
            "it, or delete it to start afresh"
        )

    from jaxslam.progress import Progress

    bar = Progress(args.missions, label=f"montecarlo {args.scenario}", unit="missions")

    def progress(done, total, seconds):
        bar.phase("simulating and filtering")
        bar.update(done)

    d = cfg.detector
    try:
        with bar if writer else contextlib.nullcontext():
            bar.phase("compiling")
            result = montecarlo.run_montecarlo(
                cfg.filter_params(),
                args.scenario,
                args.missions,
                seed=args.seed,
                sim_config=sc,
                n_max=n_max,
                options=cfg.options(),
                initial_std=tuple(cfg.filter.initial_std),
                memory_gb=args.memory_gb,
                chunk=args.chunk,
                devices=devices,
                progress=progress if writer else None,
                compass=not args.no_compass,
                detector=cfg.detector_params(),
                tol=d.tol,
                checkpoint=checkpoint if writer else None,
            )
    except montecarlo.CheckpointError as e:
        raise CliError(str(e)) from None
    if not writer:
        return None
    summary = montecarlo.summarize(result)
    summary.update(
        scenario=args.scenario,
        realistic=sc.realistic,
        seed=args.seed,
        devices=len(jax.devices()) if devices is None else devices,
        processes=jax.process_count(),
        device_kind=jax.devices()[0].device_kind,
        compass=not args.no_compass,
        config=cfg.to_dict(),
        missions=args.missions,
        **_provenance(),
    )
    with outputs.atomic_directory(out) as tmp:
        writers.write_montecarlo(tmp, args.scenario, result, summary)
    checkpoint.unlink(missing_ok=True)  # the results are in place: nothing left to resume
    return out, result, summary
