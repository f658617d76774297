"""The import rules of docs/architecture.md, checked over the source: the ground package ``core/`` imports no other
package of the project, the model layer ``modules/`` imports only itself and ``core/``, the simulator's room
``pipelines/closed_loop/`` reads no dataset release (``pipelines/datasets/``), and nothing imports an entry point
(``train.py``, ``evaluate.py``). Every import counts, also one inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("core", "modules", "pipelines", "datamodules")
ENTRY_POINTS = {"train", "evaluate"}
PROJECT = {*PACKAGES, *ENTRY_POINTS}

# (room, what it may not import): a room is a dotted module prefix, and so is what it may not import.
FORBIDDEN = (
    ("core", ("modules", "pipelines", "datamodules")),
    ("modules", ("pipelines", "datamodules")),
    ("pipelines.closed_loop", ("pipelines.datasets",)),
)


def imports(path: Path, module: str) -> list[list[str]]:
    """Per import statement of ``path`` (the module ``module``), the project names it may bring in: the module
    and, for ``from X import y``, also ``X.y`` (y may be a submodule); relative imports resolved."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.extend([alias.name] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            package = module.split(".")
            if node.level:
                package = package[: len(package) - node.level + (path.name == "__init__.py")]
                base = ".".join([*package, node.module] if node.module else package)
            else:
                base = node.module or ""
            found.append([base, *(f"{base}.{alias.name}" for alias in node.names)])
    return [names for names in found if names[0].split(".")[0] in PROJECT]


def within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(root: Path) -> list[str]:
    """One line per import that breaks a rule, as ``file: imports name (rule)``."""
    found = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            module = ".".join(path.relative_to(root).with_suffix("").parts)
            for names in imports(path, module):
                if names[0].split(".")[0] in ENTRY_POINTS:
                    found.append(f"{path.relative_to(root)}: imports {names[0]} (nothing imports an entry point)")
                for room, banned in FORBIDDEN:
                    hit = [n for n in names if within(module, room) and any(within(n, b) for b in banned)]
                    if hit:
                        found.append(f"{path.relative_to(root)}: imports {hit[0]} ({room} may not import "
                                     f"{', '.join(banned)})")
    return found


def write(root: Path, relative: str, text: str) -> None:
    path = root / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_the_source_keeps_the_import_rules():
    assert violations(ROOT) == []


def test_each_rule_catches_its_breach(tmp_path):
    write(tmp_path, "core/shapes.py", "import numpy\nfrom modules.mpc import rollout\n")
    write(tmp_path, "modules/model.py", "def late():\n    from pipelines.features import build_step\n")
    write(tmp_path, "modules/ok.py", "from core.geometry import wrap_angle\nfrom modules import mpc\n")
    write(tmp_path, "pipelines/closed_loop/sim.py", "from ..datasets.nuplan import map_reader\n")
    write(tmp_path, "pipelines/tools/trace.py", "import evaluate as ev\n")
    write(tmp_path, "pipelines/closed_loop/ok.py", "from pipelines import features\n")
    write(tmp_path, "pipelines/closed_loop/sub/deep.py", "from ... import datasets\n")
    write(tmp_path, "datamodules/dm.py", "from pipelines.features import build_sample\n")
    found = violations(tmp_path)
    assert found == [
        "core/shapes.py: imports modules.mpc (core may not import modules, pipelines, datamodules)",
        "modules/model.py: imports pipelines.features (modules may not import pipelines, datamodules)",
        "pipelines/closed_loop/sim.py: imports pipelines.datasets.nuplan (pipelines.closed_loop may not import "
        "pipelines.datasets)",
        "pipelines/closed_loop/sub/deep.py: imports pipelines.datasets (pipelines.closed_loop may not import "
        "pipelines.datasets)",
        "pipelines/tools/trace.py: imports evaluate (nothing imports an entry point)",
    ]
