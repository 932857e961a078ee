"""The layers import one way: gateway (the crane) <- sim (the simulated machine) <- verification <- tests.

A product module that imports the simulator or the proof would ship them to the crane and let a test helper
change what runs there; `gateway run` must start with neither loaded (nor matplotlib).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("gateway", "sim", "verification")
"""Lowest first: a package may import those before it, never those after it."""
LAZY_ALLOWED = {("gateway/cli.py", "verification")}
"""`gateway bench` imports the bench inside its command function, only when it runs."""


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(top-level package, at module level?) of every absolute import in a file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top_level = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name.split(".")[0], id(node) in top_level) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module.split(".")[0], id(node) in top_level))
    return out


@pytest.mark.parametrize("layer", LAYERS)
def test_no_module_imports_a_layer_above_its_own(layer):
    above = set(LAYERS[LAYERS.index(layer) + 1:])
    wrong = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for package, module_level in _imports(path):
            if package in above and not (not module_level and (rel, package) in LAZY_ALLOWED):
                wrong.append(f"{rel} imports {package}" + ("" if module_level else " (in a function)"))
    assert not wrong, wrong


def test_gateway_run_loads_no_simulator_verification_or_plotting():
    code = ("import sys\nfrom gateway import cli\n"
            "try:\n    cli.main(['run', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted({m for m in sys.modules}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    modules = set(ast.literal_eval(r.stdout.strip().splitlines()[-1]))
    loaded = {m.split(".")[0] for m in modules}
    assert "gateway" in loaded  # the check sees the modules the run path loads
    assert not loaded & {"sim", "verification", "matplotlib", "pytest", "hypothesis", "scipy", "selenium"}, \
        sorted(loaded)
    offline = {"gateway.calibrate", "gateway.twinmodel", "gateway.validate", "gateway.analyze_map",
               "gateway.twin_view", "gateway.replay", "gateway.monitor"}
    assert not modules & offline, sorted(modules & offline)              # offline tools stay off the run path


def test_the_crane_installs_only_what_it_runs():
    """The package's own dependencies are what `gateway run` needs; plots and the tests' references are extras,
    and no product module imports them at module level (filterpy is the estimator's reference in the tests)."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    names = {d.split(">")[0].split("<")[0].split("=")[0].strip() for d in project["dependencies"]}
    assert names == {"numpy", "python-can", "cantools"}, names
    assert "matplotlib>=3.8" in project["optional-dependencies"]["plots"]
    wrong = [f"{p.relative_to(ROOT)} imports {pkg}" for p in sorted((ROOT / "gateway").rglob("*.py"))
             for pkg, module_level in _imports(p) if pkg in ("matplotlib", "filterpy") and module_level]
    assert not wrong, wrong


def test_plots_without_matplotlib_name_the_extra(monkeypatch):
    from gateway.errors import InputError, require_plotting

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(InputError, match=r"lp19-gateway\[plots\]") as info:
        require_plotting("gateway analyze --plot")
    assert str(info.value).startswith("gateway analyze --plot: plots need matplotlib")
    assert info.value.exit_code == 2
