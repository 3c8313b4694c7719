"""The package's floors: each part of `halo_policy` may import only the parts below it, and no part
reaches into another's private names. Read from the source (every import, at module level or inside
a function), so a wrong arrow fails here and not, months later, as a circular import.

`WRONG_TODAY` lists the arrows that exist and must go (issue 35, the house restructuring). It can
only shrink: an arrow listed here that the code no longer has fails too, so the list stays true."""

from __future__ import annotations

import ast
from pathlib import Path

import halo_policy

PACKAGE = Path(halo_policy.__file__).parent
# constants and small utilities: they import nothing of ours
BASE = {"suite", "recipe", "presets", "workers", "plotting", "answers"}
BELOW_TRAIN = BASE | {"envs", "data", "vqa", "models", "baselines"}

# what each part may import; the network (models) stands on the base alone: it knows no simulator,
# no dataset and no question generator
ALLOWED: dict[str, set[str]] = {
    **{name: set() for name in BASE},
    "envs": BASE,
    "data": BASE | {"envs"},
    "vqa": BASE | {"envs", "data"},
    "models": BASE,
    "baselines": BASE | {"envs", "data", "vqa", "models"},
    "train": BELOW_TRAIN,
    "eval": BELOW_TRAIN | {"train"},
    "analysis": BELOW_TRAIN | {"train", "eval"},
    "deploy": BELOW_TRAIN | {"train", "eval"},
    "stages": BELOW_TRAIN | {"train", "eval"},
    "pipeline": BELOW_TRAIN | {"train", "eval", "stages"},
    "bench": BELOW_TRAIN | {"train", "eval", "stages"},
    "cli": BELOW_TRAIN | {"train", "eval", "analysis", "deploy", "stages", "pipeline", "bench"},
}

WRONG_TODAY = {
    ("data", "vqa"),  # data/export_lerobot.py exports the question file beside the episodes
}


def _part(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path):
    """(module, names) of every absolute import of halo_policy in the file."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("halo_policy"):
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("halo_policy"):
                    yield a.name, []
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            raise AssertionError(f"{path}: relative import; write it as `from halo_policy... import`")


def _arrows():
    arrows: dict[tuple[str, str], list[str]] = {}
    private = set()
    for path in sorted(PACKAGE.rglob("*.py")):
        part, rel = _part(path), path.relative_to(PACKAGE).as_posix()
        for module, names in _imports(path):
            parts = module.split(".")
            targets = [parts[1]] if len(parts) > 1 else names  # `from halo_policy import recipe`
            for target in targets:
                if target != part and target != "__init__":
                    arrows.setdefault((part, target), []).append(rel)
            if len(parts) > 1 and parts[1] != part:
                private |= {(rel, module, n) for n in names if n.startswith("_") and not n.startswith("__")}
    return arrows, private


def test_every_part_is_placed_on_a_floor():
    parts = {_part(p) for p in PACKAGE.rglob("*.py")} - {"__init__"}
    assert parts <= set(ALLOWED), f"place {sorted(parts - set(ALLOWED))} in ALLOWED"


def test_no_new_arrow_points_up_and_the_known_ones_are_still_listed_only_while_they_exist():
    arrows, _ = _arrows()
    wrong = {a: files for a, files in arrows.items() if a[1] not in ALLOWED[a[0]]}
    new = {f"{a} -> {b} ({', '.join(sorted(set(files)))})" for (a, b), files in wrong.items()
           if (a, b) not in WRONG_TODAY}
    assert not new, f"imports against the floors: {sorted(new)}"
    gone = WRONG_TODAY - set(wrong)
    assert not gone, f"fixed, so remove them from WRONG_TODAY: {sorted(gone)}"


def test_no_part_imports_another_parts_private_names():
    _, private = _arrows()
    assert not private, f"private names imported across parts: {sorted(private)}"
