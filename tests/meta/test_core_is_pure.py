"""The core is pure numpy/scipy: no I/O, clocks, global randomness or transport (style anchor G13)."""

import ast
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "swarmctl" / "core"
FORBIDDEN_MODULES = {
    "asyncio",
    "yaml",
    "rerun",
    "pymavlink",
    "mavsdk",
    "time",
    "datetime",
    "socket",
    "logging",
    "random",
    "os",
    "io",
    "pathlib",
    "json",
    "swarmctl.runtime",
    "swarmctl.config",
    "sitl",
}
FORBIDDEN_CALLS = {"open", "print", "input"}


def _imports(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_core_imports_nothing_impure():
    files = sorted(CORE.glob("*.py"))
    assert len(files) >= 7
    for path in files:
        tree = ast.parse(path.read_text())
        for name in _imports(tree):
            root = {name, name.split(".")[0], ".".join(name.split(".")[:2])}
            assert not root & FORBIDDEN_MODULES, f"{path.name} imports {name}"
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id not in FORBIDDEN_CALLS, f"{path.name} calls {node.func.id}()"
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute):
                # np.random.<global function> (seed, rand, normal, ...) is global state; default_rng is not
                if node.value.attr == "random" and node.attr not in (
                    "default_rng",
                    "Generator",
                    "SeedSequence",
                ):
                    raise AssertionError(f"{path.name} uses np.random.{node.attr}")


def test_every_stage_cites_its_equation():
    labels = {
        "relative_localization.py": "estimator",
        "target_filter.py": "correctDKF",
        "pattern.py": "oscillator",
        "controller.py": "formationtrackingcontrol",
        "graph.py": "Theorem 2",
    }
    for name, label in labels.items():
        assert label in (CORE / name).read_text().split('"""')[1], name
