"""The package's shape: one namespace, imports in one direction, light relay roles.

The layers, bottom to top, are the README's layout table, read here: a package's layer is
the number of the row that names it, and a package docstring that gives its layer says the
same number. Within the model (layer 1), MODEL_ORDER ranks its modules: each imports only
those before it.

No module imports from a layer above its own, no import of a testudo module sits inside a
function (that is how cycles used to be dodged), and the modules form no import cycle.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

# package -> folder of the checkout (pyproject.toml's package-dir mapping)
FOLDERS = {
    "testudo": ROOT / "testudo",
    "testudo.agents": ROOT / "agents",
    "testudo.network": ROOT / "network",
    "testudo.analysis": ROOT / "analysis",
    "testudo.dashboard": ROOT / "dashboard",
    "testudo.scenarios": ROOT / "scenarios",
}
BARE = ("agents", "network", "analysis", "dashboard", "scenarios")


MODEL_ORDER = (
    "errors",
    "schema",
    "message_base",
    "realtime_messages",
    "live_commands",
    "messages",
    "attack_reach",
    "attack_deception",
    "attack_timing",
    "attack_schedule",
    "attack_config",
    "hosts_config",
    "controller",
    "attacker",
    "formation",
    "scenario_toml",
    "scenario_raw",
    "scenario_types",
    "scenario_load",
    "scenario",
)
README = (ROOT / "README.md").read_text()


def readme_layers() -> dict[str, int]:
    """{package below testudo ("model", "__main__", ...): layer} from the README's table."""
    table = README[README.index("## Layout") :]
    out = {}
    for row in re.finditer(r"^\| (\d+) \| (.*?) \|", table, flags=re.M):
        for name in re.findall(r"`testudo\.(\w+)`", row[2]):
            out[name] = int(row[1])
    return out


LAYERS = readme_layers()


def layer(module: str) -> int:
    parts = module.split(".")
    if parts[0] != "testudo":
        raise ValueError(module)
    if len(parts) == 1:
        return 1  # the package root: re-exports of the model (the library loads lazily)
    if parts[1] not in LAYERS:
        raise AssertionError(f"{module}: no layer assigned; add it to tests/test_layers.py")
    return LAYERS[parts[1]]


def modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def _imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, inside a function) for every import of `path`."""
    tree = ast.parse(path.read_text(), str(path))
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    found.append((f"relative import (level {child.level})", child.lineno, False))
                    continue
                for a in child.names:  # `from testudo.network import names` imports a module
                    full = f"{base}.{a.name}"
                    found.append((full if full in ALL else base, child.lineno, in_function))
            visit(child, inner)

    visit(tree, False)
    return found


ALL = modules()


def test_the_readme_gives_every_package_one_layer():
    """Every package of the checkout is in one row of the table, and the rows count 1 to 7."""
    folders = {p.name for p in (ROOT / "testudo").iterdir() if (p / "__init__.py").exists()}
    assert set(LAYERS) == folders | set(BARE) | {"__main__"}
    assert sorted(set(LAYERS.values())) == list(range(1, 8))


def test_package_docstrings_give_the_readmes_layer():
    """A package (or module) docstring that says "layer N" says the README's number."""
    said = []
    for name, path in ALL.items():
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        for m in re.finditer(r"\b[Ll]ayer (\d+)\b", doc):
            if int(m[1]) != layer(name):
                said.append(f"{path.relative_to(ROOT)}: says layer {m[1]}, README {layer(name)}")
    assert said == []


def test_the_map_of_modules_is_complete():
    assert len(ALL) > 60 and "testudo.network.proxy" in ALL and "testudo.agents.core" in ALL
    for name in ALL:
        layer(name)  # every module has a layer


def test_imports_point_down_and_never_hide_in_functions():
    problems = []
    for name, path in ALL.items():
        for target, line, in_function in _imports(name, path):
            where = f"{path.relative_to(ROOT)}:{line}"
            if target.startswith("relative import"):
                problems.append(f"{where}: {target}: testudo imports absolutely")
                continue
            if target.split(".")[0] in BARE:
                problems.append(f"{where}: bare `{target}` (use testudo.{target})")
            if not target.startswith("testudo"):
                continue
            if in_function:
                problems.append(f"{where}: imports {target} inside a function")
            if layer(target) > layer(name):
                problems.append(
                    f"{where}: {name} (layer {layer(name)}) imports {target} "
                    f"(layer {layer(target)})"
                )
    assert problems == []


def test_no_import_cycles():
    graph = {
        name: {t for t, _l, _f in _imports(name, path) if t in ALL and t != name}
        for name, path in ALL.items()
    }
    state: dict[str, int] = {}

    def visit(n: str, trail: list[str]) -> None:
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*trail, n, m]))
            if m not in state:
                visit(m, [*trail, n])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [])


def test_library_layers_raise_their_own_errors_not_the_clis():
    offenders = [
        str(path.relative_to(ROOT))
        for name, path in ALL.items()
        if layer(name) < 7 and "UsageError" in path.read_text()
    ]
    assert offenders == []


def test_tests_and_docs_use_the_namespace():
    bare = []
    for path in (ROOT / "tests").glob("*.py"):
        for target, line, _f in _imports("tests", path):
            if target.split(".")[0] in BARE:
                bare.append(f"{path.name}:{line}: {target}")
    assert bare == []


def _fresh_python(code: str) -> subprocess.CompletedProcess[str]:
    """`code` run in a fresh interpreter (-P: the checkout is not on sys.path), as a role is."""
    return subprocess.run(
        [sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True
    )


@pytest.mark.process
@pytest.mark.parametrize(
    "module",
    [
        "testudo.network.proxy",
        "testudo.network.recorder",
        "testudo.network.clock",
        "testudo.frontend.commands.record",
        "testudo.frontend.commands.proxy",
        "testudo.frontend.commands.clock",
        "testudo.frontend.commands.router",
    ],
)
def test_relay_roles_load_neither_scipy_nor_filterpy(module):
    code = (
        f"import sys, {module}; "
        "print(','.join(m for m in ('scipy', 'filterpy') if m in sys.modules))"
    )
    out = _fresh_python(code)
    assert out.stdout.strip() == "", f"{module} loads {out.stdout.strip()}"


@pytest.mark.process
def test_the_launcher_loads_no_scipy_for_a_stable_a():
    """scipy.linalg would delay the launcher before it starts the hub; the precision horizon
    needs it only for an unstable A (agents/precision.py)."""
    code = (
        "import sys, testudo.frontend.commands.run; "
        "from testudo.frontend.run_drive import precision_horizon; "
        "from testudo.model.scenario import load_scenario; "
        "h = precision_horizon(load_scenario('formation-wedge')); "
        "print(h.step, 'scipy' in sys.modules)"
    )
    out = _fresh_python(code)
    assert out.stdout.split() == ["None", "False"]


LAUNCHED_ROLES = ["proxy", "clock", "record", "router", "agent"]


@pytest.mark.process
@pytest.mark.parametrize("role", LAUNCHED_ROLES)
def test_launched_roles_load_neither_pydantic_nor_tyro(role):
    """pydantic and tyro are slow to import, and every role starts with the run: the scenario
    schema is msgspec's (testudo/model/schema.py), the launcher's argv is parsed by
    testudo/frontend/commands/argv.py. The role is loaded as the launcher starts it, through
    the CLI."""
    module = f"testudo.frontend.commands.{role}"
    code = (
        f"import sys, testudo.frontend.cli, {module}; "
        "print(','.join(m for m in ('pydantic', 'tyro') if m in sys.modules))"
    )
    out = _fresh_python(code)
    assert out.stdout.strip() == "", f"{module} loads {out.stdout.strip()}"


@pytest.mark.process
def test_agent_role_loads_the_kalman_module_alone():
    """filterpy's package __init__ pulls in scipy.stats, slow to import in every agent
    process."""
    code = (
        "import sys, testudo.frontend.commands.agent, testudo.network.agent_host as h; "
        "from testudo.agents.observer import KalmanFilter; "
        "print(KalmanFilter.__module__, sorted(m for m in sys.modules if m.split('.')[0] in "
        "('scipy', 'filterpy')))"
    )
    out = _fresh_python(code)
    assert out.stdout.split() == [
        "filterpy.kalman.kalman_filter",
        "['filterpy.common.helpers',",
        "'filterpy.kalman.kalman_filter']",
    ]


@pytest.mark.process
def test_the_real_filterpy_still_imports_after_the_kalman_module_alone():
    code = (
        "from testudo.agents.observer import KalmanFilter; import filterpy.kalman as k; "
        "import filterpy; print(k.KalmanFilter is KalmanFilter, filterpy.__version__, "
        "k.UnscentedKalmanFilter.__name__, filterpy.stats.logpdf([0.0], [0.0], [[1.0]]))"
    )
    out = _fresh_python(code)
    assert out.stdout.split()[:3] == ["True", "2.0.0", "UnscentedKalmanFilter"]
    assert float(out.stdout.split()[3]) == pytest.approx(-0.5 * np.log(2 * np.pi), rel=1e-12)


def test_the_models_modules_import_in_order():
    """Within the model, a module imports only the model's modules before it in MODEL_ORDER."""
    found = {f"testudo.model.{m}" for m in MODEL_ORDER} | {"testudo.model"}
    assert {n for n in ALL if n.startswith("testudo.model")} == found
    problems = []
    for m in MODEL_ORDER:
        name = f"testudo.model.{m}"
        for target, line, _f in _imports(name, ALL[name]):
            if target.startswith("testudo.model."):
                other = target.split(".")[2]
                if MODEL_ORDER.index(other) >= MODEL_ORDER.index(m):
                    problems.append(f"{name}:{line} imports {target}")
    assert problems == []


@pytest.mark.process
@pytest.mark.parametrize("module", ["testudo", "testudo.analysis", "testudo.logformat.mcap_log"])
def test_the_library_and_the_record_format_load_no_zenoh_scipy_or_viser(module):
    code = (
        f"import sys, {module}; "
        "print(','.join(m for m in ('zenoh', 'scipy', 'viser') if m in sys.modules))"
    )
    out = _fresh_python(code)
    assert out.stdout.strip() == "", f"{module} loads {out.stdout.strip()}"
