"""No import runs up a floor: the layers of docs/index.md ("Layers") hold for every module of the package.

Each module of ``torchrl_dali`` is parsed (no import runs): every ``import`` / ``from ... import`` statement,
at the top level or inside a function, a method or an ``if TYPE_CHECKING:`` block, names a unit (a subpackage
or a top-level module). An import is allowed within its own unit or down to a lower floor; one up a floor, or
across to another unit of the same floor, fails the test, named with its file and line.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchrl_dali"
ROOT_UNIT = "torchrl_dali"
VERSION = "__version__"  # the root's own constant, set before any submodule loads: readable from every floor


def floors() -> dict[str, int]:
    """``{unit: floor}`` from the table under docs/index.md's "## Layers" heading."""
    text = (ROOT / "docs" / "index.md").read_text()
    section = text.split("\n## Layers\n", 1)[1].split("\n## ", 1)[0]
    table = {}
    for floor, units in re.findall(r"^\| (\d+) \| ([^|]+) \|", section, re.M):
        for unit in re.findall(r"`([\w.]+)`", units):
            assert unit not in table, f"docs/index.md places {unit!r} on two floors"
            table[unit] = int(floor)
    assert table, "docs/index.md has no floor table under '## Layers'"
    return table


def unit_of(module: str) -> str:
    """``torchrl_dali.training.loop`` -> ``training``; the root package (and ``__main__``) -> ``torchrl_dali``."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] == "__main__":
        return ROOT_UNIT
    return parts[1]


def is_submodule(dotted: str) -> bool:
    relative = Path(*dotted.split(".")[1:])
    return (PACKAGE / relative).with_suffix(".py").is_file() or (PACKAGE / relative / "__init__.py").is_file()


def module_name(path: Path, root: Path) -> tuple[str, bool]:
    """The dotted name of a file of the package under ``root`` and whether it is a package's ``__init__``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def imported_units(source: str, module: str, is_package: bool = False) -> list[tuple[int, str, str]]:
    """``(line, unit, statement)`` of every import of a ``torchrl_dali`` module in ``source`` (of ``module``)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == ROOT_UNIT:
                    found.append((node.lineno, unit_of(alias.name), f"import {alias.name}"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against the importing module's package
                package = module.split(".") if is_package else module.split(".")[:-1]
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != ROOT_UNIT:
                continue
            for alias in node.names:
                statement = f"from {target} import {alias.name}"
                if target != ROOT_UNIT:
                    found.append((node.lineno, unit_of(target), statement))
                elif alias.name == VERSION:
                    continue
                elif is_submodule(f"{ROOT_UNIT}.{alias.name}"):
                    found.append((node.lineno, alias.name, statement))
                else:  # a lazy name of the root (make_agent, ...): the root's floor
                    found.append((node.lineno, ROOT_UNIT, statement))
    return found


def violations(table: dict[str, int], files: list[Path], root: Path = ROOT) -> list[str]:
    """Every import of ``files`` (of the package under ``root``) that runs up or across a floor, and every
    unit the table lacks."""
    found = []
    for path in files:
        module, is_package = module_name(path, root)
        where = path.relative_to(root)
        unit = unit_of(module)
        if unit not in table:
            found.append(f"{where}: unit {unit!r} is on no floor of docs/index.md")
            continue
        for line, target, statement in imported_units(path.read_text(), module, is_package):
            if target == unit:
                continue
            if target not in table:
                found.append(f"{where}:{line}: {statement}: unit {target!r} is on no floor")
            elif table[target] >= table[unit]:
                way = "up" if table[target] > table[unit] else "across"
                found.append(
                    f"{where}:{line}: {statement} runs {way} from {unit} (floor {table[unit]}) "
                    f"to {target} (floor {table[target]})"
                )
    return found


def test_no_import_runs_up_a_floor():
    found = violations(floors(), sorted(PACKAGE.rglob("*.py")))
    assert not found, "imports against the layers of docs/index.md:\n" + "\n".join(found)


def test_every_floor_names_a_unit_that_exists():
    for unit in floors():
        assert unit == ROOT_UNIT or is_submodule(f"{ROOT_UNIT}.{unit}"), f"docs/index.md names {unit!r}"


def test_the_check_sees_imports_inside_functions_and_names_them(tmp_path):
    table = {"_constants": 0, "envs": 1, "training": 5, "evaluation": 6, ROOT_UNIT: 9}
    source = (
        "from torchrl_dali import _constants, __version__\n"
        "from torchrl_dali.envs import make_env\n"
        "def evaluate_later():\n"
        "    from torchrl_dali.evaluation.zero_shot import evaluate\n"
        "    from . import checkpoint\n"
        "    import torchrl_dali\n"
    )
    lines = imported_units(source, "torchrl_dali.training.loop")
    assert [(line, unit) for line, unit, _ in lines] == [
        (1, "_constants"),
        (2, "envs"),
        (4, "evaluation"),
        (5, "training"),
        (6, ROOT_UNIT),
    ]
    module = tmp_path / "torchrl_dali" / "training" / "loop.py"
    module.parent.mkdir(parents=True)
    module.write_text(source)
    found = violations(table, [module], root=tmp_path)
    assert len(found) == 2
    assert (
        "loop.py:4: from torchrl_dali.evaluation.zero_shot import evaluate runs up from training (floor 5)" in found[0]
    )
    assert "loop.py:6: import torchrl_dali runs up" in found[1]
