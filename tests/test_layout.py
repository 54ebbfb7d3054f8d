"""The house rules of the layout, checked: the core imports no I/O, no module imports in a circle."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pieso_hil.core.formula import compile_vector
from pieso_hil.core.identified_model import IdentifiedModel
from sim.plant import RegressorPlant

from .conftest import REPO, run_cli

PACKAGES = ("pieso_hil", "drivers", "sim")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Each project module's project imports, module-level and in functions alike."""
    modules = {_module_name(p): p for package in PACKAGES for p in (REPO / package).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found: set[str] = set()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        typing_only = {  # ``if TYPE_CHECKING:`` imports are for annotations, never run
            id(inner)
            for node in ast.walk(tree)
            if isinstance(node, ast.If)
            and isinstance(node.test, ast.Name)
            and node.test.id == "TYPE_CHECKING"
            for inner in ast.walk(node)
        }
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            found |= {t for t in targets if t in modules and t != name}
        graph[name] = found
    return graph


def test_no_module_imports_another_in_a_circle() -> None:
    graph = _imports()
    package_inits = {
        name for name in graph if (REPO / name.replace(".", "/") / "__init__.py").exists()
    }
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(name: str, stack: list[str]) -> None:
        state[name] = 1
        for child in sorted(
            graph[name] - package_inits
        ):  # a package's __init__ is not a module's job
            if state.get(child) == 1:
                cycles.append(
                    stack[stack.index(child) :] + [child] if child in stack else [name, child]
                )
            elif child not in state:
                visit(child, [*stack, child])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert cycles == []


def test_the_core_imports_no_io_and_nothing_of_the_emulator() -> None:
    graph = _imports()
    core = {name for name in graph if name.startswith("pieso_hil.core")}
    reached = {target for name in core for target in graph[name]}
    assert not {
        t
        for t in reached
        if t.startswith(("sim", "drivers", "pieso_hil.runtime", "pieso_hil.sinks"))
    }
    loaded = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, pieso_hil.core.pipeline; print(sorted(m for m in sys.modules if m.split('.')[0] in ('sim', 'drivers', 'can', 'zenoh', 'rerun')))",
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
    )
    assert loaded.stdout.strip() == "[]"


@pytest.mark.parametrize(
    ("terms", "theta", "linear", "rtol"),
    [
        (["u", "x2", "1"], [100.0, -1.8, -5.0], True, 1e-8),
        (
            ["u", "x2", "1", "tanh(x2/0.02)"],
            [100.0, -1.8, -5.0, -3.0],
            False,
            1e-3,
        ),  # sharp near v = 0
        (["u", "sin(t)"], [2.0, 1.0], False, 1e-7),
    ],
)
def test_the_cores_identified_model_matches_a_fine_runge_kutta_reference(
    terms: list[str], theta: list[float], linear: bool, rtol: float
) -> None:
    """Exact (matrix exponential) where psi is affine, RK4 on 1 ms substeps otherwise; the
    reference is the emulator's own RK4 plant on 0.1 ms substeps."""
    psi = compile_vector(terms, 2, "observer.regressor")
    model, reference = (
        IdentifiedModel(psi, 2, 0.0, theta),
        RegressorPlant(2, 0.0, theta, psi, max_step=1e-4),
    )
    assert model.linear is linear
    inputs = np.random.default_rng(7).uniform(-1.0, 1.0, 300)
    x = y = np.array([0.1, -0.2])
    for j, u in enumerate(inputs):
        x = model.advance(j * 0.01, x, float(u), 0.01)
        y = reference.advance(j * 0.01, y, float(u), 0.01)
    assert np.allclose(x, y, rtol=rtol, atol=1e-9)


def test_the_shipped_configs_run_from_any_working_directory(tmp_path: Path) -> None:
    """A shipped config names its emulator and Zenoh files as ``configs/...``: they are read from
    the working directory, then from the checkout (before, the Zenoh fallback looked under
    ``pieso_hil/sinks`` and the emulator's path only resolved from the checkout's top)."""
    from pieso_hil.paths import PROJECT_ROOT
    from pieso_hil.sinks.zenoh.keys import DEFAULT_CONFIG, resolve_config_path

    assert PROJECT_ROOT == REPO
    done = run_cli(
        "run",
        str(REPO / "configs" / "arm6_demo.yaml"),
        *("--duration", "1", "--out", str(tmp_path / "runs")),
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert len(list((tmp_path / "runs").glob("*/elbow/identified.yaml"))) == 1
    zenoh = subprocess.run(
        [
            sys.executable,
            "-c",
            "from pieso_hil.sinks.zenoh.keys import *; import sys;"
            f" sys.stdout.write(str(resolve_config_path({DEFAULT_CONFIG!r})))",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert zenoh.stdout == str(REPO / DEFAULT_CONFIG), zenoh.stderr
    assert resolve_config_path(DEFAULT_CONFIG).exists()
