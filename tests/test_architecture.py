"""The import graph keeps its layers: no edge from a lower layer to a higher one.

Read from the source (every ``import`` statement, at module level or inside a function), so
a lazy import cannot hide an edge. The layers, lowest first:

1. ``defaults`` (plain values) and ``contracts`` (StepInputs, StepOutputs, FilterOptions,
   status codes): nothing else of the package;
2. the models and the log format: ``models``, ``logs``, ``outputs``, ``progress``, ...;
3. the simulator, the gridder, the converters: never the filter or the detector;
4. association, loop detector, the filter (``ekf``);
5. drivers and the pipeline (``montecarlo``, ``runner``, ``pipeline``, ``writers``, ...);
6. the command line (``cli``, its argument parsers ``parsers``, ``__main__``), which nothing
   of the library imports.

``tuning`` depends on ``jaxslam``, never the reverse; nothing in either loads ``experiments``.
"""

import ast
import pathlib
from functools import cache

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("jaxslam", "tuning")

# Modules that sit above the filter (the drivers, the pipeline, the command line).
ABOVE_FILTER = {
    "jaxslam.capacity",
    "jaxslam.cli",
    "jaxslam.parsers",
    "jaxslam.__main__",
    "jaxslam.commands",
    "jaxslam.config",
    "jaxslam.montecarlo",
    "jaxslam.pipeline",
    "jaxslam.runner",
    "jaxslam.writers",
}
FILTER = {"jaxslam.ekf", "jaxslam.association", "jaxslam.loop_closure"}
# Lower layers: what they may not import.
# The bottom layer: the only modules of the project each may import.
ONLY = {
    "jaxslam.defaults": set(),
    "jaxslam.contracts": {"jaxslam.defaults"},
    "jaxslam.models": {"jaxslam.defaults", "jaxslam.contracts"},
    "jaxslam.outputs": set(),
    "jaxslam.progress": set(),
    "jaxslam.small_linalg": set(),
    "jaxslam.xla_setup": set(),
}
RULES = {
    "jaxslam.logs": FILTER | ABOVE_FILTER | {"jaxslam.sim", "jaxslam.grid"},
    "jaxslam.sim": FILTER | ABOVE_FILTER | {"jaxslam.logs", "jaxslam.grid"},
    "jaxslam.grid": FILTER | ABOVE_FILTER | {"jaxslam.sim"},
    "jaxslam.convert": FILTER | ABOVE_FILTER | {"jaxslam.grid"},
    "jaxslam.association": ABOVE_FILTER | {"jaxslam.ekf", "jaxslam.loop_closure", "jaxslam.sim"},
    "jaxslam.loop_closure": ABOVE_FILTER | {"jaxslam.ekf", "jaxslam.sim", "jaxslam.grid"},
    "jaxslam.ekf": ABOVE_FILTER | {"jaxslam.sim", "jaxslam.grid", "jaxslam.logs"},
    "jaxslam.metrics": FILTER | ABOVE_FILTER,
    "jaxslam.plotting": FILTER | ABOVE_FILTER,
}


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def modules() -> dict[str, pathlib.Path]:
    return {module_name(f): f for pkg in PACKAGES for f in sorted((ROOT / pkg).rglob("*.py"))}


def _resolve(name: str) -> str:
    """The module a dotted import name refers to (``jaxslam.ekf.run_filter`` ->
    ``jaxslam.ekf``; ``jaxslam.ekf`` -> itself)."""
    mods = modules()
    while name and name not in mods and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


@cache
def imports_of(mod: str) -> frozenset[str]:
    """Every module of the project that ``mod`` imports, and every literal string naming a
    script under ``experiments/`` (a script loaded by path)."""
    path = modules()[mod]
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            names = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if "experiments/" in node.value and node.value.endswith(".py"):
                found.add("experiments")
            continue
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            if top in ("experiments",):
                found.add("experiments")
            elif top in PACKAGES:
                found.add(_resolve(name))
    found.discard(mod)
    return frozenset(found)


def _forbidden(target: str, banned: set[str]) -> bool:
    return any(target == b or target.startswith(b + ".") for b in banned)


def test_the_scanner_sees_imports_inside_functions_and_relative_ones():
    """The checker itself: it must find the lazy and the relative imports of known modules."""
    assert "jaxslam.ekf" in imports_of("jaxslam.runner") or "jaxslam.ekf" in imports_of(
        "jaxslam.pipeline"
    )
    assert "jaxslam.convert.mrclam" in imports_of("jaxslam.convert")
    assert "jaxslam.contracts" in imports_of("jaxslam.sim")


@pytest.mark.parametrize("mod", sorted(RULES))
def test_lower_layers_do_not_import_higher_ones(mod):
    targets = [m for m in modules() if m == mod or m.startswith(mod + ".")]
    assert targets, f"no module {mod}"
    bad = {
        (m, t)
        for m in targets
        for t in imports_of(m)
        if _forbidden(t, RULES[mod]) and not (t == mod or t.startswith(mod + "."))
    }
    assert not bad, f"lower layer imports a higher one: {sorted(bad)}"


@pytest.mark.parametrize("mod", sorted(ONLY))
def test_the_bottom_layer_imports_only_what_it_may(mod):
    assert imports_of(mod) <= ONLY[mod], sorted(imports_of(mod) - ONLY[mod])


def test_the_simulator_and_the_gridder_do_not_import_the_filter():
    for mod in ("jaxslam.sim", "jaxslam.grid"):
        assert not imports_of(mod) & FILTER, mod


def test_the_package_never_imports_tuning_or_experiments():
    bad = {
        (m, t)
        for m in modules()
        if m.startswith("jaxslam")
        for t in imports_of(m)
        if t.startswith("tuning") or t == "experiments"
    }
    assert not bad, sorted(bad)


def test_tuning_never_imports_experiments_or_the_command_line_module():
    bad = {
        (m, t)
        for m in modules()
        if m.startswith("tuning")
        for t in imports_of(m)
        if t == "experiments" or t in ("jaxslam.cli", "jaxslam.parsers", "jaxslam.__main__")
    }
    assert not bad, sorted(bad)


def test_the_library_never_imports_the_command_line():
    cli = {"jaxslam.cli", "jaxslam.parsers", "jaxslam.__main__"}
    bad = {
        (m, t)
        for m in modules()
        if m.startswith("jaxslam") and m not in cli
        for t in imports_of(m)
        if t in cli
    }
    assert not bad, sorted(bad)


def test_module_level_imports_have_no_cycle():
    """Module-level imports only (function-level ones are lazy by design)."""

    def top_level(mod):
        tree = ast.parse(modules()[mod].read_text())
        out = set()
        for node in tree.body:
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            out |= {_resolve(n) for n in names if n.split(".")[0] in PACKAGES}
        out.discard(mod)
        out.discard(mod.split(".")[0])  # "from jaxslam import x": the package's lazy table
        return out

    graph = {m: top_level(m) for m in modules()}
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for n in graph.get(m, ()):
            if state.get(n) == 1:
                raise AssertionError(f"import cycle: {' -> '.join([*stack, m, n])}")
            if n not in state:
                visit(n, [*stack, m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def test_no_module_shadows_a_builtin_or_a_standard_module():
    import builtins
    import sys

    names = set(dir(builtins)) | set(sys.stdlib_module_names) | {"tuning", "jaxslam"}
    for pkg_dir in [ROOT / "jaxslam", ROOT / "tuning", ROOT / "experiments"]:
        for f in pkg_dir.rglob("*.py"):
            stem = f.stem
            if stem in ("__init__", "__main__"):
                continue
            own = pkg_dir.name if pkg_dir.name != "experiments" else None
            assert stem not in names or stem == own, f"{f.relative_to(ROOT)} shadows {stem!r}"


def test_the_command_line_module_only_parses_and_prints():
    """Issue 19: ``jaxslam/cli.py`` stays under 350 lines, and holds no work: it reaches the
    library through ``commands`` (the work), ``parsers`` (the arguments) and ``outputs``
    (streams and signals), never the filter, the drivers or the writers directly."""
    path = ROOT / "jaxslam" / "cli.py"
    lines = path.read_text().count("\n")
    assert lines < 350, f"jaxslam/cli.py has {lines} lines"
    work = {"jaxslam.ekf", "jaxslam.writers", "jaxslam.runner", "jaxslam.association"}
    work |= {"jaxslam.montecarlo", "jaxslam.sim", "jaxslam.loop_closure"}
    assert not imports_of("jaxslam.cli") & work, sorted(imports_of("jaxslam.cli") & work)


def test_the_code_layout_in_the_docs_names_every_module_and_only_existing_ones():
    """docs/README.md's "Code layout" names each module of ``jaxslam`` and ``tuning`` (a new
    module is placed in its layer there), and every ``name.py`` it names exists."""
    import re

    text = (ROOT / "docs" / "README.md").read_text()
    layout = text[text.index("## Code layout") :]
    layout = layout[: layout.find("\n## ", 3)] if "\n## " in layout[3:] else layout
    named = set(re.findall(r"`(?:jaxslam/|tuning/)?([\w]+\.py)`", layout))
    files = {f.name for pkg in PACKAGES for f in (ROOT / pkg).glob("*.py")} - {"__init__.py"}
    assert files - named == set(), f"modules missing from the docs' code layout: {files - named}"
    assert named - files == set(), f"the docs' code layout names no such module: {named - files}"
    assert "`convert/`" in layout
