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
from jaxslam.progress import Progress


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
    source = t.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenario", choices=sim.SCENARIOS, help="mission shape (simulated)")
    source.add_argument(
        "--logs",
        nargs="+",
        metavar="LOG_DIR",
        help="training logs with their true loop events (loops_gt.csv) instead of simulation",
    )
    t.add_argument(
        "--test-logs",
        nargs="+",
        metavar="LOG_DIR",
        default=None,
        help="held-out logs of --logs (default: the scores are on the training logs only)",
    )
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
    t.add_argument(
        "--search",
        default="thresholds",
        choices=("thresholds", "filter", "all"),
        help="what is searched: the detector thresholds on one filter pass per mission; the "
        "filter settings (noise sigmas, gate probabilities, tentative window, bias noise) with "
        "the base thresholds; or both (each filter setting's thresholds searched on its passes)",
    )
    t.add_argument(
        "--filter-candidates",
        type=count(1),
        default=16,
        help="filter settings scored (the base config first); each costs a pass per mission",
    )
    t.add_argument(
        "--filter-method",
        default="lhs",
        choices=("lhs", "random", "cem", "grad"),
        help="filter searcher (grad: Adam on the smooth objective through the filter)",
    )
    t.add_argument(
        "--per-round", type=count(1), default=8, help="filter settings per round (one batch)"
    )
    t.add_argument(
        "--filter-settings",
        default=None,
        help="comma-separated filter settings to search (default: the seven noise sigmas, "
        "gate_prob, new_landmark_prob, tentative_window and the enabled bias states' noise)",
    )
    t.add_argument(
        "--ate-weight",
        type=finite_float(0),
        default=0.0,
        help="lambda of the combined objective: objective - lambda * mean(ATE / dead reckoning)",
    )
    t.add_argument(
        "--max-ate-ratio",
        type=finite_float(0, lo_open=True),
        default=1.05,
        help="a filter setting whose mean ATE exceeds this times the base config's is not taken",
    )
    t.add_argument(
        "--memory-gb",
        type=finite_float(0, lo_open=True),
        default=1.0,
        help="filter outputs held by one batched call of the joint search [GiB]",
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


def _tune_fingerprint(args, cfg: Config, test_missions: int) -> str:
    settings = {
        "cfg": cfg.to_dict(),
        "scenario": args.scenario,
        "missions": args.missions,
        **({"logs": [args.logs, args.test_logs]} if args.logs else {}),
        "test_missions": test_missions,
        "candidates": args.candidates,
        "method": args.method,
        "objective": [args.objective, args.beta, args.min_precision],
        "steps": args.steps,
        "starts": args.starts,
        "n_max": args.n_max,
        "seed": args.seed,
    }
    if args.search != "thresholds":  # a threshold search keeps the fingerprint it had
        settings["joint"] = [
            args.search,
            args.filter_candidates,
            args.filter_method,
            args.per_round,
            args.filter_settings,
            args.ate_weight,
            args.max_ate_ratio,
        ]
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _work_folder(args, out: Path, fingerprint: str) -> Path:
    """The work folder of ``out``, checked: refused without ``--resume`` when it holds
    earlier work, or with it when that work was of other settings."""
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
    return work


def _filter_space(args, cfg: Config):
    from tuning.space import FILTER_NAMES, FilterSpace

    if args.filter_settings is None:
        return FilterSpace.of(model=cfg.model.nav_model())
    names = tuple(n.strip() for n in args.filter_settings.split(",") if n.strip())
    unknown = [n for n in names if n not in FILTER_NAMES]
    if unknown or not names or len(set(names)) != len(names):
        raise CliError(
            f"--filter-settings: {', '.join(unknown) or args.filter_settings!r} is not a list "
            f"of distinct filter settings; searchable: {', '.join(FILTER_NAMES)}"
        )
    return FilterSpace.of(names)


def _scores(counts, score, ate=None, dr=None) -> dict:
    tp, fp, fn = (int(x) for x in counts)
    out = {
        "objective": float(score),
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "precision": tp / (tp + fp) if tp + fp else 1.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
        "f1": 2 * tp / (2 * tp + fp + fn) if 2 * tp + fp + fn else 1.0,
    }
    if ate is not None:  # null without truth
        out["ate_m"] = _finite(np.mean(ate))
        out["ate_over_dr"] = _finite(np.mean(np.asarray(ate) / np.maximum(dr, 1e-12)))
    return out


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def cmd_tune(args) -> None:
    """``jaxslam tune``: search the detector's thresholds (and, with ``--search filter|all``,
    the filter settings) on simulated missions."""
    import jax

    out = Path(args.out)
    _check_out(out)
    report_path = out.with_name(out.stem + ".report.json")
    plot_path = out.with_name(out.stem + ".png")
    logs = [*(args.logs or []), *(args.test_logs or [])]
    _check_writes("jaxslam tune", out, [report_path, plot_path], [args.config, *logs])
    if args.test_logs and not args.logs:
        raise CliError("--test-logs needs --logs (the training logs)")
    cfg = _tune_config(args)
    if args.search != "thresholds":
        space = _filter_space(args, cfg)
    elif args.logs:  # the thresholds on the logs' own passes: the joint path, filter frozen
        from tuning.space import FilterSpace

        space = FilterSpace()
    else:
        space = None
    if cfg.filter.dtype == "float64":
        jax.config.update("jax_enable_x64", True)

    from tuning.objectives import Objective

    objective = Objective(args.objective, args.beta, args.min_precision)
    test_missions = args.test_missions or args.missions
    fingerprint = _tune_fingerprint(args, cfg, test_missions)
    work = _work_folder(args, out, fingerprint)
    work.mkdir(parents=True, exist_ok=True)
    # What --resume reads back is checked before any work: one line naming a bad file.
    state_path = work / "state.json"
    state = _read_json(state_path, dict) if state_path.is_file() else None
    write_text_atomic(work / "fingerprint.json", json.dumps({"fingerprint": fingerprint}))
    run = _Tuning(args, cfg, objective, work, state_path, test_missions)
    if space is None:
        report, tuned = run.thresholds(state)
    else:
        report, tuned = run.joint(state, space)
    outputs.mark_file(out, "jaxslam tune")  # first: the files below are this command's
    (_plot_search if space is None else _plot_joint)(report, plot_path)
    write_text_atomic(report_path, json.dumps(report, indent=2))
    write_text_atomic(out, cfg.updated(tuned, str(out)).dumps())  # what we write must load
    shutil.rmtree(work, ignore_errors=True)
    tr, te = report["train"], report["test"]
    best = "tuned" if space is None else "joint"
    print(
        f"wrote {out}: {args.objective} train {tr['default']['objective']:.3f} -> "
        f"{tr[best]['objective']:.3f}, test {te['default']['objective']:.3f} -> "
        f"{te[best]['objective']:.3f} ({report['evaluations']} settings scored in "
        f"{report['search_seconds']:.1f} s; report {report_path}, plot {plot_path})"
    )


class _Tuning:
    """One ``jaxslam tune`` run: its settings, work folder and the two searches."""

    def __init__(self, args, cfg, objective, work, state_path, test_missions):
        self.args, self.cfg, self.objective = args, cfg, objective
        self.work, self.state_path, self.test_missions = work, state_path, test_missions

    def _checked(self, state, why) -> None:
        if state is not None and why:
            raise CliError(f"{self.state_path}: {why}; delete it to start afresh")

    def _header(self) -> dict:
        a = self.args
        return {
            "scenario": a.scenario,
            "logs": {"train": a.logs, "test": a.test_logs} if a.logs else None,
            "sim": self.cfg.to_dict()["sim"],
            "anchor": self.cfg.detector.anchor,
            "objective": {"name": a.objective, "beta": a.beta, "min_precision": a.min_precision},
            "method": a.method,
            "search": a.search,
            "missions": {
                "train": a.missions,
                "test": self.test_missions,
                "train_seed": a.seed,
                "test_seed": a.seed + 100000,
            },
        }

    def _search_settings(self):
        from tuning import search as search_mod

        a = self.args
        return search_mod.SearchSettings(
            candidates=a.candidates, seed=a.seed, starts=a.starts, steps=a.steps
        )

    def thresholds(self, state) -> tuple[dict, dict]:
        """The threshold search on one filter pass per mission (the filtered missions kept in
        the work folder)."""
        from tuning import problem as problem_mod
        from tuning import search as search_mod
        from tuning.space import SearchSpace

        a, cfg = self.args, self.cfg
        if state is not None:
            self._checked(state, search_mod.check_state(state, a.method, a.seed))

        def problem(name: str, missions: int, seed: int):
            path = self.work / f"{name}.npz"
            if path.is_file():
                try:
                    return problem_mod.load(path)
                except ValueError as e:  # a corrupt or foreign file: one line, nothing unpickled
                    raise CliError(f"{path}: {_one_line(e)}; delete it to start afresh") from None
            p = problem_mod.simulate(
                a.scenario,
                cfg,
                missions=missions,
                seed=seed,
                n_max=a.n_max,
                progress=_Progress(f"filtering {name} missions"),
            )
            problem_mod.save(p, path)
            return p

        t0 = time.perf_counter()
        train = problem("train", a.missions, a.seed)
        test = problem("test", self.test_missions, a.seed + 100000)
        filter_seconds = time.perf_counter() - t0
        base = cfg.detector_params(cfg.dtype)
        space = SearchSpace()
        evaluator = search_mod.Evaluator(train, space, self.objective, base)
        result = search_mod.search(
            evaluator,
            a.method,
            self._search_settings(),
            state=state,
            checkpoint=lambda s: write_text_atomic(self.state_path, json.dumps(s)),
            progress=_Progress(f"{a.method} search rounds"),
        )
        tester = search_mod.Evaluator(test, space, self.objective, base)
        units = np.stack([space.unit_of(base), result.best_unit])
        train_scores, train_counts = evaluator.scores(units)
        test_scores, test_counts = tester.scores(units)
        report = {
            **self._header(),
            "events": {"train": train.n_events, "test": test.n_events},
            "default": {k: float(getattr(cfg.detector, k)) for k in space.names},
            "tuned": result.best,
            "train": {
                "default": _scores(train_counts[0], train_scores[0]),
                "tuned": _scores(train_counts[1], train_scores[1]),
            },
            "test": {
                "default": _scores(test_counts[0], test_scores[0]),
                "tuned": _scores(test_counts[1], test_scores[1]),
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
        return report, {"detector": result.best}

    def _evaluate(self, missions, space, units, n_max, name):
        from tuning import joint as joint_mod

        params = space.params(units, self.cfg.filter_params(self.cfg.dtype))
        total = units.shape[0] * missions.count
        with Progress(total, f"filtering {name} missions", "filter passes") as bar:
            bar.phase("filtering")
            return joint_mod.evaluate(
                missions,
                params,
                self.cfg,
                n_max=n_max,
                memory_gb=self.args.memory_gb,
                progress=lambda done, total, sec: _update(bar, done, total),
            )

    def _missions(self):
        """The training and test missions: simulated (the test ones from seed + 100000), or
        read from --logs / --test-logs (without test logs the training logs are scored)."""
        from jaxslam.logs import read_log
        from tuning import joint as joint_mod

        a, cfg = self.args, self.cfg
        if a.logs:
            train_logs = [read_log(p) for p in a.logs]
            test_logs = [read_log(p) for p in a.test_logs] if a.test_logs else None
            try:
                train = joint_mod.from_logs(train_logs, cfg)
                test = joint_mod.from_logs(test_logs, cfg) if test_logs else train
            except ValueError as e:
                raise CliError(_one_line(e)) from None
            return train, test
        print(f"simulating {a.missions} training missions", file=sys.stderr)
        train = joint_mod.simulate(a.scenario, cfg, missions=a.missions, seed=a.seed)
        print(f"simulating {self.test_missions} test missions", file=sys.stderr)
        test = joint_mod.simulate(
            a.scenario, cfg, missions=self.test_missions, seed=a.seed + 100000
        )
        return train, test

    def joint(self, state, space) -> tuple[dict, dict]:
        """Filter settings searched (with the thresholds of each, for ``--search all``); the
        missions are simulated again on resume (deterministic), the search state kept after
        every round."""
        from tuning import joint as joint_mod
        from tuning import problem as problem_mod
        from tuning import search as search_mod
        from tuning.space import SearchSpace

        a, cfg = self.args, self.cfg
        settings = joint_mod.JointSettings(
            search="all" if a.search == "thresholds" else a.search,
            method=a.filter_method,
            candidates=a.filter_candidates,
            per_round=a.per_round,
            seed=a.seed,
            threshold_method=a.method,
            thresholds=self._search_settings(),
            ate_weight=a.ate_weight,
            max_ate_ratio=a.max_ate_ratio,
            memory_gb=a.memory_gb,
        )
        if state is not None:
            self._checked(state, joint_mod.check_state(state, settings))
        train, test = self._missions()
        if a.logs:
            n_max = a.n_max or cfg.filter.n_max
        else:
            n_max = a.n_max or problem_mod.auto_n_max(a.scenario, cfg.sim)
        passes = a.filter_candidates * a.missions
        with Progress(passes, f"{a.search} search", "filter passes") as bar:
            bar.phase("filtering")
            result = joint_mod.search(
                train,
                cfg,
                space,
                self.objective,
                settings,
                n_max=n_max,
                state=state,
                checkpoint=lambda s: write_text_atomic(self.state_path, json.dumps(s)),
                progress=lambda done, total, sec: _update(bar, done, total),
            )
        tspace = SearchSpace()
        base_det = cfg.detector_params(cfg.dtype)
        base_t = tspace.unit_of(base_det)
        best = result.best
        units = np.stack([space.base_unit(), result.unit[best]])
        tr_base = self._evaluate(train, space, units, n_max, "train")
        # thresholds only: the threshold search on the base config's passes (in "all", the
        # inner search of the base setting, which is the first scored)
        if settings.search == "all":
            thr_unit = result.threshold_unit[0]
        else:
            print("thresholds-only search on the base config's passes", file=sys.stderr)
            ev = search_mod.Evaluator(tr_base.problems[0], tspace, self.objective, base_det)
            thr_unit = search_mod.search(ev, a.method, self._search_settings()).best_unit
        t_ev = self._evaluate(test, space, units, n_max, "test")

        def scored(problem, t_unit, ate, dr):
            e = search_mod.Evaluator(problem, tspace, self.objective, base_det)
            s, c = e.scores(np.asarray(t_unit)[None, :])
            return _scores(c[0], s[0], ate, dr)

        rows = {
            "default": (0, base_t),
            "thresholds_only": (0, thr_unit),
            "joint": (1, result.threshold_unit[best]),
        }
        filter_best = space.changes(result.unit[best], cfg)
        thresholds_best = tspace.as_dict(result.threshold_unit[best])
        report = {
            **self._header(),
            "filter_method": a.filter_method,
            "missions": {
                **self._header()["missions"],
                "train": train.count,
                "test": test.count,
                "names": {"train": train.names, "test": test.names},
            },
            "filter_settings": list(space.names),
            "ate_weight": a.ate_weight,
            "max_ate_ratio": a.max_ate_ratio,
            "events": {
                "train": int(sum(len(e) for e in train.events)),
                "test": int(sum(len(e) for e in test.events)),
            },
            "default": {
                "filter": space.as_dict(space.base_unit(), cfg),
                "detector": tspace.as_dict(base_t),
            },
            "thresholds_only": {"detector": tspace.as_dict(thr_unit)},
            "joint": {"filter": space.as_dict(result.unit[best], cfg), "detector": thresholds_best},
            "train": {
                k: scored(tr_base.problems[i], u, tr_base.ate[i], train.dr_ate)
                for k, (i, u) in rows.items()
            },
            "test": {
                k: scored(t_ev.problems[i], u, t_ev.ate[i], test.dr_ate)
                for k, (i, u) in rows.items()
            },
            "dead_reckoning_ate_m": {
                "train": _finite(np.mean(train.dr_ate)),
                "test": _finite(np.mean(test.dr_ate)),
            },
            "evaluations": int(result.unit.shape[0]),
            "threshold_evaluations": result.threshold_evaluations,
            "gradient_evaluations": result.gradient_evaluations,
            "filter_passes": result.filter_passes + units.shape[0] * (train.count + test.count),
            "search_seconds": result.seconds,
            "history": {
                "score": result.score.tolist(),
                "objective": result.objective.tolist(),
                "ate_m": [_finite(x) for x in result.ate.mean(axis=1)],
                "round": result.rounds.tolist(),
                "settings": [space.as_dict(u, cfg) for u in result.unit],
            },
        }
        return report, {**filter_best, "detector": thresholds_best}


def _update(bar, done: int, total: int) -> None:
    bar.total = float(total)
    bar.update(done)


def _figure(size):
    from matplotlib.figure import Figure

    return Figure(figsize=size)


def _save(fig, path: Path) -> None:
    with outputs.atomic_file(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)


def _plot_search(report: dict, path: Path) -> None:
    h = report["history"]
    fig = _figure((11, 4))
    axes = fig.subplots(1, 2)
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
    _save(fig, path)


def _plot_joint(report: dict, path: Path) -> None:
    h = report["history"]
    fig = _figure((11, 4))
    axes = fig.subplots(1, 2)
    ax = axes[0]
    best = np.maximum.accumulate(np.asarray(h["score"], float))
    ax.plot(h["objective"], ".", ms=5, alpha=0.6, label="filter setting (its best thresholds)")
    ax.plot(best, "-", color="C3", label="best ranked so far")
    ax.axhline(report["train"]["default"]["objective"], color="k", ls="--", lw=1, label="default")
    ax.axhline(
        report["train"]["thresholds_only"]["objective"],
        color="C2",
        ls=":",
        lw=1,
        label="thresholds only",
    )
    ax.set_xlabel("filter settings scored")
    ax.set_ylabel(f"{report['objective']['name']} (train)")
    where = report["scenario"] or f"{len(report['missions']['names']['train'])} logs"
    ax.set_title(f"{report['search']} search ({report['filter_method']}), {where}")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    ate = [np.nan if v is None else v for v in h["ate_m"]]  # no truth: nothing to draw
    ax.scatter(ate, h["objective"], c=h["round"], s=12, cmap="viridis")
    ax.plot(ate[0], h["objective"][0], "k+", ms=12, label="base config")
    i = int(np.argmax(h["score"]))
    ax.plot(ate[i], h["objective"][i], "r*", ms=12, label="chosen")
    ax.set_xlabel("mean ATE [m] (train)")
    ax.set_ylabel(f"{report['objective']['name']} (train)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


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
    from jaxslam.progress import Progress
    from tuning import noise as noise_mod

    t0 = time.perf_counter()
    # A ticker line every few seconds while a round (minutes) runs. The stages: the
    # association rounds (at most), then the standard errors; they take very unequal times,
    # so no time-left guess.
    with Progress(args.max_rounds + 1, label="fit-noise", unit="stages") as bar:
        bar.time_left = False
        fit = noise_mod.fit_noise(
            logs,
            cfg,
            max_rounds=args.max_rounds,
            max_steps=args.max_steps,
            progress=bar.note,
            verbose=args.verbose,
            phase=bar.stage,
        )
        # does each bias state of the model earn its place? (no state: nothing to run)
        bar.phase("likelihood-ratio tests of the bias states")
        tests = noise_mod.bias_state_tests(logs, cfg, fit.noise, labels=fit.labels)
        bar.update(args.max_rounds + 1)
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
        "gradients": fit.gradients,  # reverse-mode passes through the filter, all told
        "nis": fit.nis,
        "bias_states": tests,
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
    unsupported = [
        f"{s} (LR {t['lr']:.1f} < {t['threshold']:.1f})"
        for s, t in tests.items()
        if not t["supported"]
    ]
    if unsupported:
        print(
            "  bias states these logs do not support (likelihood ratio against the model "
            f"without each, 95 %): {', '.join(unsupported)}; switch them off in the config's "
            "model section: a state kept costs accuracy where there is no bias "
            "(docs/bias-states.md)",
            file=sys.stderr,
        )
    nav = fit.nis.get("navigation", {})
    if nav.get("inside") is False:
        print("  warning: navigation NIS outside its 95% chi-square interval", file=sys.stderr)
