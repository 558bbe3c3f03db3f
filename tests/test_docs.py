"""The README and docs/ say what the code does: every command line shown in their fenced code
blocks names a ``jaxslam`` sub-command, option, script or make target that exists (checked
against ``--help``, so the docs and ``--help`` cannot drift apart), the cheap ones run for
real against a small simulated log, and every relative link and image resolves.

Everything runs in-process (``jaxslam.cli.main``, the scripts through ``runpy``): the test is
about what the docs show, not about the process.
"""

from __future__ import annotations

import json
import re
import runpy
import sys
from pathlib import Path

import pytest

from jaxslam import cli

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SMALL = {"sim": {"max_duration": 40.0}, "filter": {"n_max": 16}}
# Commands run for real (with SMALL); the others are checked against their --help only.
RUN_FOR_REAL = ("simulate", "run")
# Placeholders the docs use, and what a real run puts in their place.
PLACEHOLDERS = ("LOG_DIR", "OUT", "DIR", "CFG.json")


def fenced_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of each logical line inside a fenced shell block of ``path`` (```sh
    or no language; not ```python or ```json), with backslash continuations joined and ``#``
    comments removed."""
    out, block, shell, start, pending = [], False, False, 0, ""
    for number, line in enumerate(path.read_text().split("\n"), 1):
        if line.lstrip().startswith("```"):
            block = not block
            shell = line.strip()[3:] in ("", "sh", "bash", "console", "shell")
            continue
        if not (block and shell):
            continue
        if not pending:
            start = number
        line = re.sub(r"(^|\s)#.*$", "", line)
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        out.append((start, pending + line))
        pending = ""
    return out


# A command starts at the word itself (not inside a path such as jaxslam/cli.py).
COMMAND = re.compile(r"(?<![\w/.-])(jaxslam|python|make)(?=\s)")


def shown_commands() -> list[tuple[str, str, list[str]]]:
    """(where, program, arguments) of every ``jaxslam``, ``python experiments/...`` and
    ``make`` command line in the fenced blocks of the README and docs/*.md. Two commands on
    one line (docs/scaling.md shows two hosts side by side) are two commands."""
    found = []
    for path in DOCS:
        for number, line in fenced_lines(path):
            starts = [m.start() for m in COMMAND.finditer(line)]
            for a, b in zip(starts, [*starts[1:], len(line)][: len(starts)], strict=True):
                program, *args = line[a:b].split()
                if program == "python" and not (args and args[0].startswith("experiments/")):
                    continue
                if program == "make" and a != len(line) - len(line.lstrip()):
                    continue  # "make" inside a sentence, not a command
                found.append((f"{path.relative_to(ROOT)}:{number}", program, args))
    return found


def options(args: list[str]) -> list[str]:
    """The ``--options`` named in ``args`` (optional groups ``[--x V]`` included), up to a
    bare ``--`` (what follows is passed on)."""
    names = []
    for token in args:
        token = token.strip("[]")
        if token == "--":
            break
        if re.fullmatch(r"--[a-z][a-z0-9-]*(=.*)?", token):
            names.append(token.split("=")[0])
    return names


def sub_command(args: list[str]) -> list[str]:
    """The sub-command path of ``jaxslam args``: ``["run"]``, ``["convert", "mrclam"]``."""
    path = [args[0]]
    if args[0] == "convert":
        path.append(args[1])
    return path


def jaxslam(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def help_options(text: str) -> set[str]:
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text))


JAXSLAM = [(w, a) for w, p, a in shown_commands() if p == "jaxslam"]
SCRIPTS = [(w, a) for w, p, a in shown_commands() if p == "python"]
MAKE = [(w, a) for w, p, a in shown_commands() if p == "make"]


def test_the_docs_show_commands_of_each_kind():
    # the parser finds what the pages show (a parser that found nothing would pass the rest)
    assert len(JAXSLAM) >= 20 and len(SCRIPTS) >= 10 and len(MAKE) >= 5
    subs = {sub_command(a)[0] for _, a in JAXSLAM}
    assert {"simulate", "run", "montecarlo", "tune", "fit-noise", "convert"} <= subs
    assert any(a[:1] == ["montecarlo"] and "--coordinator" in a for _, a in JAXSLAM)
    assert (ROOT / "experiments" / "readme_example.py").is_file()


def test_the_readme_lists_every_command(capsys):
    """The README's command list names every sub-command ``jaxslam --help`` has."""
    rc, out, _ = jaxslam(capsys, "--help")
    assert rc == 0
    commands = re.search(r"\{([a-z,-]+)\}", out).group(1).split(",")
    readme = {sub_command(a)[0] for w, a in JAXSLAM if w.startswith("README.md")}
    assert set(commands) == readme


@pytest.mark.parametrize(("where", "args"), JAXSLAM, ids=[w for w, _ in JAXSLAM])
def test_jaxslam_command_and_options_exist(capsys, where, args):
    path = sub_command(args)
    rc, out, err = jaxslam(capsys, *path, "--help")
    assert rc == 0, f"{where}: jaxslam {' '.join(path)} --help: {err}"
    missing = set(options(args)) - help_options(out)
    assert not missing, f"{where}: jaxslam {' '.join(path)} has no option {sorted(missing)}"


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A folder with the small config; real runs of the docs' commands happen there."""
    where = tmp_path_factory.mktemp("docs")
    (where / "small.json").write_text(json.dumps(SMALL))
    return where


def concrete(args: list[str], where: Path) -> list[str]:
    """``args`` with the optional groups dropped and the placeholders filled in."""
    text = re.sub(r"\[[^\[\]]*\](\s*\[[^\[\]]*\])*", " ", " ".join(args))
    argv = []
    for token in text.split():
        argv.append(str(where / token) if token in PLACEHOLDERS else token)
    return argv


# The lines of RUN_FOR_REAL, each once (the README and docs/command-line.md show the same ones
# with and without optional groups), simulate first: run reads the log it wrote.
REAL = sorted(
    {tuple(concrete(a, Path())): a for _, a in JAXSLAM if a[0] in RUN_FOR_REAL}.values(),
    key=lambda a: RUN_FOR_REAL.index(a[0]),
)


def test_simulate_and_run_as_shown_write_their_outputs(capsys, small):
    """The ``simulate`` and ``run`` lines as the docs show them (optional options left out,
    the small config added) run and write what the docs say."""
    assert {a[0] for a in REAL} == set(RUN_FOR_REAL)
    for args in REAL:
        argv = [*concrete(list(args), small), "--config", small / "small.json"]
        rc, out, err = jaxslam(capsys, *argv)
        assert rc == 0, f"jaxslam {' '.join(map(str, argv))}: {err}"
    log = small / "LOG_DIR"
    assert (log / "mission.json").is_file() and (log / "imu.csv").is_file()
    name = json.loads((log / "mission.json").read_text())["name"]
    result = small / "OUT" / name
    for file in ("trajectory.tum", "map.csv", "report.json", "figure.png"):
        assert (result / file).is_file(), file
    assert json.loads((result / "report.json").read_text())["slam"]["ate_rmse"] < 5.0


def script_help(monkeypatch, capsys, script: Path) -> str:
    """``python script --help``, in-process: the script's folder first on ``sys.path`` as
    Python puts it."""
    monkeypatch.syspath_prepend(str(script.parent))
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(script), run_name="__main__")
    assert done.value.code in (0, None)
    return capsys.readouterr().out


SCRIPT_ARGS: dict[str, set[str]] = {}
for _, _args in SCRIPTS:
    SCRIPT_ARGS.setdefault(_args[0], set()).update(options(_args[1:]))


@pytest.mark.parametrize("script", sorted(SCRIPT_ARGS))
def test_experiment_scripts_and_options_exist(monkeypatch, capsys, script):
    path = ROOT / script
    assert path.is_file(), f"{script}: no such script"
    missing = SCRIPT_ARGS[script] - help_options(script_help(monkeypatch, capsys, path))
    assert not missing, f"{script} has no option {sorted(missing)}"


def make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([a-z][a-z-]*):", text, flags=re.M))


@pytest.mark.parametrize(("where", "args"), MAKE, ids=[w for w, _ in MAKE])
def test_make_targets_exist(where, args):
    assert args and args[0] in make_targets(), f"{where}: no make target {args[:1]}"


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[^\w\s-]", "", heading.strip().lower())
    return re.sub(r"\s", "-", text)


def anchors(path: Path) -> set[str]:
    return {slug(h) for h in re.findall(r"^#+\s+(.*)$", path.read_text(), flags=re.M)}


def test_every_relative_link_and_image_resolves():
    broken = []
    for path in DOCS:
        text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target):
                continue  # https:, mailto:
            file, _, anchor = target.partition("#")
            resolved = (path.parent / file).resolve() if file else path
            if not resolved.exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
            elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                broken.append(f"{path.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, broken
    assert len(LINK.findall((ROOT / "docs" / "README.md").read_text())) >= 11  # the index


def test_readme_example_is_the_readmes_code():
    """experiments/readme_example.py (tests/test_cli.py runs it) is the README's ten lines."""
    readme = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme, flags=re.S).group(1)
    script = (ROOT / "experiments" / "readme_example.py").read_text()
    body = script.split('"""', 2)[2].strip()
    assert [line for line in code.split("\n") if line] == [
        line for line in body.split("\n") if line
    ]


def test_experiments_readme_names_every_script():
    """experiments/README.md names each script of experiments/ (a new script gets its row, or
    for a helper a mention), so a reader finds what measured each number."""
    text = (ROOT / "experiments" / "README.md").read_text()
    scripts = sorted(p.name for p in (ROOT / "experiments").glob("*.py"))
    missing = [name for name in scripts if f"`{name}`" not in text]
    assert not missing, f"experiments/README.md does not name {missing}"
