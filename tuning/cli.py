"""``jaxslam tune`` and ``jaxslam fit-noise``: registered with the ``jaxslam`` command line
through the ``jaxslam.commands`` entry point, so that ``jaxslam`` never imports ``tuning``.

Both write their results atomically (a temporary sibling renamed into place), check before any
work that they may (never over their own inputs, nor over files they did not write: a
sidecar ``.TUNED.json.jaxslam-output`` marks theirs). ``tune`` keeps its work in
``TUNED.json.work/`` (the filtered missions and the searcher's state after every round);
``--resume`` continues from there after an interruption, and a rerun without it is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from jaxslam import config as config_mod
from jaxslam import outputs
from jaxslam.argtypes import SEED, CliError, HelpFormatter, count, finite_float
from jaxslam.config import Config
from jaxslam.outputs import write_text_atomic


def register(sub) -> None:
    """Add the tuning commands to ``jaxslam``'s sub-command parser."""
    from jaxslam import sim
    from tuning.objectives import OBJECTIVES
    from tuning.search import METHODS

    t = sub.add_parser(
        "tune",
        help="search loop-detector thresholds on simulated missions like yours",
        description="Search dt1, dt2, dt3, dist and dist_fraction to maximize loop-detection "
        "quality over simulated missions (the filter runs once per mission); the reported "
        "score is on fresh test missions.",
        formatter_class=HelpFormatter,
    )
    t.add_argument("--scenario", required=True, choices=sim.SCENARIOS, help="mission shape")
    t.add_argument("--realistic", action="store_true", help="compass bias and DVL scale error")
    t.add_argument(
        "--clutter", type=finite_float(0), default=None, help="clutter returns per second"
    )
    t.add_argument(
        "--density",
        type=finite_float(0, lo_open=True),
        default=None,
        help="landmarks per 100 m of path (default 5)",
    )
    t.add_argument("--missions", type=count(1), default=32, help="training missions B")
    t.add_argument("--test-missions", type=count(1), default=None, help="test missions (default B)")
    t.add_argument("--candidates", type=count(1), default=256, help="settings scored (budget K)")
    t.add_argument("--method", default="lhs", choices=METHODS, help="searcher")
    t.add_argument("--objective", default="f1", choices=OBJECTIVES, help="what to maximize")
    t.add_argument("--beta", type=finite_float(0, lo_open=True), default=1.0, help="beta of fbeta")
    t.add_argument(
        "--min-precision", type=finite_float(0, 1), default=0.9, help="of recall_at_precision"
    )
    t.add_argument("--anchor", default=None, choices=("first", "nearest"), help="rule-4 anchor")
    t.add_argument("--steps", type=count(1), default=100, help="grad: Adam steps")
    t.add_argument("--starts", type=count(1), default=8, help="grad: starting points")
    t.add_argument(
        "--n-max",
        type=count(1, config_mod.MAX_N_MAX),
        default=None,
        help="landmark slots (default: scenario)",
    )
    t.add_argument(
        "--seed", type=SEED, default=0, help="training seed, 0 to 2**31 - 1 (test: seed + 100000)"
    )
    t.add_argument("--config", default=None, help="JSON config to start from")
    t.add_argument("--out", required=True, help="tuned config to write (TUNED.json)")
    t.add_argument("--resume", action="store_true", help="continue an interrupted search")
    t.set_defaults(func=cmd_tune)

    f = sub.add_parser(
        "fit-noise",
        help="fit noise standard deviations to mission logs (maximum likelihood)",
        description="Maximum-likelihood noise standard deviations from one or more logs; "
        "writes a config that `jaxslam run --config` accepts.",
        formatter_class=HelpFormatter,
    )
    f.add_argument("logs", nargs="+", metavar="LOG_DIR", help="mission log directories")
    f.add_argument("--out", required=True, help="config to write (NOISE.json)")
    f.add_argument("--config", default=None, help="JSON config to start from")
    f.add_argument("--max-rounds", type=count(1), default=4, help="association rounds")
    f.add_argument(
        "--max-steps",
        type=count(1),
        default=100,
        help="BFGS steps per round; the report says whether the fit converged within them",
    )
    f.add_argument("--verbose", action="store_true", help="print every BFGS step")
    f.set_defaults(func=cmd_fit_noise)


# ---------------------------------------------------------------------------------------------


def _check_out(out: Path) -> None:
    if out.is_dir():
        raise CliError(f"{out}: is a directory; --out names a JSON file")
    if out.suffix != ".json":
        raise CliError(f"{out}: --out must end in .json")


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _read_json(path: Path, kind: type):
    """The JSON value of ``path`` (a file of the work folder), which must be a ``kind``;
    anything else is a one-line :class:`CliError` naming the file."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        problem = f"not readable ({_one_line(e)}); delete it to start afresh"
        raise CliError(f"{path}: {problem}") from None
    if not isinstance(value, kind):
        raise CliError(
            f"{path}: expected a JSON {kind.__name__}, got {type(value).__name__}; "
            "delete it to start afresh"
        )
    return value


def _check_writes(command: str, out: Path, others: list[Path], inputs: list) -> None:
    """Before any work: refuse to write over an input of the command, or over files that
    ``command`` did not write; create ``out``'s folder (or fail in one line)."""
    outputs.check_not_input([out, *others], [p for p in inputs if p is not None])
    outputs.check_replaceable_file(out, command, others)
    outputs.prepare_output(out)


class _Progress:
    """A progress bar on a terminal, plain lines otherwise."""

    def __init__(self, label: str):
        self.label = label
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int, seconds: float) -> None:
        if self.tty:
            width = 30
            fill = int(width * done / max(total, 1))
            bar = "#" * fill + "." * (width - fill)
            end = "\n" if done >= total else ""
            print(
                f"\r  {self.label} [{bar}] {done}/{total} {seconds:.1f} s",
                end=end,
                file=sys.stderr,
                flush=True,
            )
        else:
            print(f"  {self.label} {done}/{total}, {seconds:.1f} s", file=sys.stderr, flush=True)


def _tune_config(args) -> Config:
    cfg = config_mod.load(args.config)
    s, detector = {}, {}
    if args.realistic:
        s["realistic"] = True
    if args.clutter is not None:
        if not args.clutter >= 0:
            raise CliError(f"--clutter must be >= 0, got {args.clutter}")
        s["clutter_rate"] = args.clutter
    if args.density is not None:
        if not args.density > 0:
            raise CliError(f"--density must be positive, got {args.density}")
        s["landmark_spacing"] = 100.0 / args.density
    if args.anchor is not None:
        detector["anchor"] = args.anchor
    for name in ("missions", "candidates", "steps", "starts"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name} must be at least 1")
    if args.test_missions is not None and args.test_missions < 1:
        raise CliError("--test-missions must be at least 1")
    return cfg.updated({"sim": s, "detector": detector}, args.config or "config")


def cmd_tune(args) -> None:
    """``jaxslam tune``: search the detector's thresholds on simulated missions."""
    import jax

    out = Path(args.out)
    _check_out(out)
    report_path = out.with_name(out.stem + ".report.json")
    plot_path = out.with_name(out.stem + ".png")
    _check_writes("jaxslam tune", out, [report_path, plot_path], [args.config])
    cfg = _tune_config(args)
    if cfg.filter.dtype == "float64":
        jax.config.update("jax_enable_x64", True)

    from tuning import problem as problem_mod
    from tuning import search as search_mod
    from tuning.objectives import Objective
    from tuning.space import SearchSpace

    objective = Objective(args.objective, args.beta, args.min_precision)
    test_missions = args.test_missions or args.missions
    fingerprint = hashlib.sha256(
        json.dumps(
            {
                "cfg": cfg.to_dict(),
                "scenario": args.scenario,
                "missions": args.missions,
                "test_missions": test_missions,
                "candidates": args.candidates,
                "method": args.method,
                "objective": [args.objective, args.beta, args.min_precision],
                "steps": args.steps,
                "starts": args.starts,
                "n_max": args.n_max,
                "seed": args.seed,
            },
            sort_keys=True,
        ).encode()
    ).hexdigest()[:16]
    work = out.with_name(out.name + ".work")
    if work.exists() and not args.resume:
        raise CliError(
            f"{work}: holds the saved work of an earlier run; pass --resume to continue it, "
            "or remove it to start afresh"
        )
    if args.resume and work.exists():
        old = _read_json(work / "fingerprint.json", dict).get("fingerprint")
        if old != fingerprint:
            raise CliError(
                f"{work}: was started with other settings; rerun with the same options, or "
                "remove it to start afresh"
            )
        print(f"resuming from {work}", file=sys.stderr)
        outputs.remove_stale_temporaries(work)  # those a kill left behind
    work.mkdir(parents=True, exist_ok=True)
    # What --resume reads back is checked before any work: one line naming a bad file.
    state_path = work / "state.json"
    state = _read_json(state_path, dict) if state_path.is_file() else None
    if state is not None:
        why = search_mod.check_state(state, args.method, args.seed)
        if why:
            raise CliError(f"{state_path}: {why}; delete it to start afresh")
    write_text_atomic(work / "fingerprint.json", json.dumps({"fingerprint": fingerprint}))

    def problem(name: str, missions: int, seed: int):
        path = work / f"{name}.npz"
        if path.is_file():
            try:
                return problem_mod.load(path)
            except ValueError as e:  # a corrupt or foreign file: one line, nothing unpickled
                raise CliError(f"{path}: {_one_line(e)}; delete it to start afresh") from None
        p = problem_mod.simulate(
            args.scenario,
            cfg,
            missions=missions,
            seed=seed,
            n_max=args.n_max,
            progress=_Progress(f"filtering {name} missions"),
        )
        problem_mod.save(p, path)
        return p

    t0 = time.perf_counter()
    train = problem("train", args.missions, args.seed)
    test = problem("test", test_missions, args.seed + 100000)
    filter_seconds = time.perf_counter() - t0
    base = cfg.detector_params(cfg.dtype)
    space = SearchSpace()
    evaluator = search_mod.Evaluator(train, space, objective, base)
    result = search_mod.search(
        evaluator,
        args.method,
        search_mod.SearchSettings(
            candidates=args.candidates, seed=args.seed, starts=args.starts, steps=args.steps
        ),
        state=state,
        checkpoint=lambda s: write_text_atomic(state_path, json.dumps(s)),
        progress=_Progress(f"{args.method} search rounds"),
    )
    tester = search_mod.Evaluator(test, space, objective, base)
    default_unit = space.unit_of(base)
    units = np.stack([default_unit, result.best_unit])
    train_scores, train_counts = evaluator.scores(units)
    test_scores, test_counts = tester.scores(units)

    tuned = cfg.updated({"detector": result.best}, str(out))  # what we write must load

    def scores(counts, score):
        tp, fp, fn = (int(x) for x in counts)
        return {
            "objective": float(score),
            "tp": tp,
            "fp": fp,
            "fn": fn,
            "precision": tp / (tp + fp) if tp + fp else 1.0,
            "recall": tp / (tp + fn) if tp + fn else 1.0,
            "f1": 2 * tp / (2 * tp + fp + fn) if 2 * tp + fp + fn else 1.0,
        }

    report = {
        "scenario": args.scenario,
        "sim": cfg.to_dict()["sim"],
        "anchor": cfg.detector.anchor,
        "objective": {
            "name": args.objective,
            "beta": args.beta,
            "min_precision": args.min_precision,
        },
        "method": args.method,
        "missions": {
            "train": args.missions,
            "test": test_missions,
            "train_seed": args.seed,
            "test_seed": args.seed + 100000,
        },
        "events": {"train": train.n_events, "test": test.n_events},
        "default": {k: float(getattr(cfg.detector, k)) for k in space.names},
        "tuned": result.best,
        "train": {
            "default": scores(train_counts[0], train_scores[0]),
            "tuned": scores(train_counts[1], train_scores[1]),
        },
        "test": {
            "default": scores(test_counts[0], test_scores[0]),
            "tuned": scores(test_counts[1], test_scores[1]),
        },
        "evaluations": result.evaluations,
        "gradient_evaluations": result.gradient_evaluations,
        "search_seconds": result.seconds,
        "filter_seconds": filter_seconds,
        "history": {
            "score": result.history["score"].tolist(),
            "best_so_far": result.history["best_so_far"].tolist(),
            "round": result.history["round"].tolist(),
            "settings": [space.as_dict(u) for u in result.history["unit"]],
        },
    }
    outputs.mark_file(out, "jaxslam tune")  # first: the files below are this command's
    _plot_search(report, plot_path)
    write_text_atomic(report_path, json.dumps(report, indent=2))
    write_text_atomic(out, tuned.dumps())
    shutil.rmtree(work, ignore_errors=True)
    tr, te = report["train"], report["test"]
    print(
        f"wrote {out}: {args.objective} train {tr['default']['objective']:.3f} -> "
        f"{tr['tuned']['objective']:.3f}, test {te['default']['objective']:.3f} -> "
        f"{te['tuned']['objective']:.3f} ({result.evaluations} settings scored in "
        f"{result.seconds:.1f} s; report {report_path}, plot {plot_path})"
    )


def _plot_search(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = report["history"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    ax.plot(h["score"], ".", ms=3, alpha=0.5, label="candidate")
    ax.plot(h["best_so_far"], "-", color="C3", label="best so far")
    ax.axhline(
        report["train"]["default"]["objective"], color="k", ls="--", lw=1, label="default (train)"
    )
    ax.set_xlabel("settings scored")
    ax.set_ylabel(f"{report['objective']['name']} (train)")
    ax.set_title(f"{report['method']} search, {report['scenario']}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    dt2 = [s["dt2"] for s in h["settings"]]
    frac = [s["dist_fraction"] for s in h["settings"]]
    sc = ax.scatter(dt2, frac, c=h["score"], s=8, cmap="viridis")
    ax.plot(
        report["default"]["dt2"], report["default"]["dist_fraction"], "k+", ms=12, label="default"
    )
    ax.plot(report["tuned"]["dt2"], report["tuned"]["dist_fraction"], "r*", ms=12, label="tuned")
    ax.set_xlabel("dt2 [s]")
    ax.set_ylabel("dist_fraction")
    ax.legend(fontsize=8)
    fig.colorbar(sc, ax=ax, label="score")
    fig.tight_layout()
    with outputs.atomic_file(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------


def cmd_fit_noise(args) -> None:
    """``jaxslam fit-noise``: fit the noise sigmas to logs by maximum likelihood."""
    import jax

    from jaxslam.logs import read_log

    out = Path(args.out)
    _check_out(out)
    report_path = out.with_name(out.stem + ".report.json")
    _check_writes("jaxslam fit-noise", out, [report_path], [args.config, *args.logs])
    if args.max_rounds < 1:
        raise CliError("--max-rounds must be at least 1")
    cfg = config_mod.load(args.config)
    if cfg.filter.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    logs = [read_log(p) for p in args.logs]
    from tuning import noise as noise_mod

    t0 = time.perf_counter()
    fit = noise_mod.fit_noise(
        logs,
        cfg,
        max_rounds=args.max_rounds,
        max_steps=args.max_steps,
        progress=lambda s: print(f"  {s}", file=sys.stderr),
        verbose=args.verbose,
    )
    seconds = time.perf_counter() - t0
    written = cfg.to_dict()
    written["noise"] = {
        **written["noise"],  # what is not fitted (a disabled bias state's noise) stays as given
        **fit.estimate,
        "standard_errors": fit.std_error,
    }
    config_mod.merge(written, str(out))  # what we write must load
    report = {
        "logs": [str(p) for p in args.logs],
        "estimate": fit.estimate,
        "std_error": fit.std_error,
        "identifiable": fit.identifiable,
        "at_floor": fit.at_floor,
        "units": {n: noise_mod.UNITS[n] for n in fit.estimate},
        "start": {
            n: float(math.exp(v))
            for n, v in zip(
                fit.estimate,
                noise_mod.theta_of(cfg.filter_params().noise, tuple(fit.estimate)),
                strict=True,
            )
        },
        "negloglik": {"start": fit.start_negloglik, "fitted": fit.negloglik},
        "association_rounds": fit.rounds,
        "labels_converged": fit.labels_converged,
        "bfgs_steps_last_round": fit.steps,
        # the last round's BFGS (its estimate is the one written): converged within --max-steps?
        "bfgs": {**fit.bfgs[-1], "rounds": fit.bfgs},
        "nis": fit.nis,
        "seconds": seconds,
    }
    outputs.mark_file(out, "jaxslam fit-noise")  # first: the files below are this command's
    write_text_atomic(report_path, json.dumps(report, indent=2))
    write_text_atomic(out, json.dumps(written, indent=2))
    floored = [n for n, f in fit.at_floor.items() if f]
    fixed = [n for n, ok in fit.identifiable.items() if not ok and n not in floored]
    parts = []
    for n in fit.estimate:
        se = fit.std_error[n]
        parts.append(f"{n} {fit.estimate[n]:.4g}" + (f" +- {se:.2g}" if se is not None else ""))
    print(f"wrote {out}: " + ", ".join(parts), file=sys.stdout)
    if fixed:
        print(
            f"  held at the starting value (no reading depends on them): {', '.join(fixed)}",
            file=sys.stderr,
        )
    if floored:
        print(
            f"  at the floor, 1/{noise_mod.FLOOR_RATIO:g} of the start (the logs cannot tell "
            f"it from zero): {', '.join(floored)}",
            file=sys.stderr,
        )
    last = fit.bfgs[-1]
    if not last["converged"]:
        print(
            f"  warning: BFGS did not converge in the last round ({last['steps']} of "
            f"--max-steps {last['max_steps']}: {last['result']}); the estimate may be off, "
            "rerun with a larger --max-steps",
            file=sys.stderr,
        )
    nav = fit.nis.get("navigation", {})
    if nav.get("inside") is False:
        print("  warning: navigation NIS outside its 95% chi-square interval", file=sys.stderr)
