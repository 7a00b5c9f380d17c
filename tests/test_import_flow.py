"""The imports between contactkit's parts follow docs/architecture.md's table (DESIGN's "Packages").

Static: every module under src/contactkit is parsed with ``ast`` (nothing is imported). Each
``import`` / ``from … import`` (module level, inside functions, under ``if TYPE_CHECKING``), each
``importlib.import_module("contactkit…")`` / ``__import__("contactkit…")`` and each
``register_lazy(name, "contactkit…")`` with a literal target is an edge from the module's part to
the target's part; an edge the table does not allow is a violation, reported as
``path:line: part imports part (module)``.

KNOWN_DEBT lists the violations still to move, each with a reason. It may only shrink: an entry that no
longer occurs fails the test (delete it), and a new violation that is not listed fails it too.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PKG = SRC / "contactkit"

#: part -> the parts it may import (besides itself and the ground floor). docs/architecture.md mirrors it.
ALLOWED: dict[str, set[str]] = {
    "ground": set(),
    "geometry": set(),
    "datasets": {"geometry"},
    "pipeline": {"geometry", "datasets"},
    "sim": {"geometry", "pipeline"},
    "models": {"geometry"},
    "train": {"models", "datasets", "geometry", "sim"},  # sim: closed-loop evaluation only
    "serve": {"models", "geometry"},
    # results: the code behind docs/results (runs the experiments, reads run folders, writes the pages)
    "results": {"train", "models", "datasets", "geometry", "sim", "pipeline", "serve"},  # serve: pages run exported models
    "cli": {"ground", "geometry", "datasets", "pipeline", "sim", "models", "train", "serve", "results"},
}

#: The ground floor: modules every part may import and that import nothing of the parts.
GROUND = {"contactkit", "contactkit.errors", "contactkit.registry", "contactkit.config", "contactkit.checkpoint",
          "contactkit.catalog", "contactkit.npzfile"}
#: The command line: may import anything. The package contactkit.cli and its submodules (one per group).
CLI = {"contactkit.cli", "contactkit.demo", "contactkit.__main__"}
CLI_PREFIX = "contactkit.cli."

#: (importing module, imported module) -> why it is still there. Only shrinks.
KNOWN_DEBT: dict[tuple[str, str], str] = {}


@dataclass(frozen=True)
class Violation:
    path: str
    line: int
    module: str
    part: str
    target: str
    target_part: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.part} imports {self.target_part} ({self.target})"


def part_of(module: str) -> str | None:
    """The table row of a contactkit module (None: not contactkit's, or no row)."""
    if module in GROUND:
        return "ground"
    if module in CLI or module.startswith(CLI_PREFIX):
        return "cli"
    head = module.split(".")
    if head[0] != "contactkit" or len(head) < 2:
        return None
    return head[1] if head[1] in ALLOWED and head[1] not in ("ground", "cli") else None


def _is_module(name: str) -> bool:
    rel = Path(*name.split("."))
    return (SRC / rel).with_suffix(".py").is_file() or (SRC / rel / "__init__.py").is_file()


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    if not level:
        return name or ""
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _literal(node: ast.AST) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def imports_of(text: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, imported contactkit module) for every import in ``text``, the module named ``module``."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node.level, node.module)
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((node.lineno, sub if a.name != "*" and _is_module(sub) else base))
        elif isinstance(node, ast.Call) and node.args:
            fn = node.func
            fname = fn.attr if isinstance(fn, ast.Attribute) else fn.id if isinstance(fn, ast.Name) else ""
            if fname in ("import_module", "__import__"):
                target = _literal(node.args[0])
                if target:
                    out.append((node.lineno, target))
            elif fname == "register_lazy" and len(node.args) > 1:
                target = _literal(node.args[1])
                if target:
                    out.append((node.lineno, target))
    return sorted({(line, t) for line, t in out if t == "contactkit" or t.startswith("contactkit.")})


def check_source(text: str, module: str, path: str | None = None, is_package: bool = False) -> list[Violation]:
    """The violations of the table in one module's source text."""
    part = part_of(module)
    if part is None:
        raise AssertionError(f"{path or module}: {module} has no row in the import table (tests/test_import_flow.py)")
    found = []
    for line, target in imports_of(text, module, is_package):
        tpart = part_of(target)
        if tpart is None:
            raise AssertionError(f"{path or module}:{line}: imports {target}, which has no row in the import table")
        if tpart in (part, "ground"):
            continue
        if tpart not in ALLOWED[part]:
            found.append(Violation(path or module, line, module, part, target, tpart))
    return found


def module_name(path: Path) -> tuple[str, bool]:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def check_tree() -> list[Violation]:
    found = []
    for path in sorted(PKG.rglob("*.py")):
        name, is_package = module_name(path)
        found += check_source(path.read_text(), name, path.relative_to(ROOT).as_posix(), is_package)
    return found


def test_every_import_between_parts_follows_the_table():
    found = check_tree()
    new = [str(v) for v in found if (v.module, v.target) not in KNOWN_DEBT]
    assert not new, "imports the table forbids (docs/architecture.md):\n" + "\n".join(new)
    seen = {(v.module, v.target) for v in found}
    gone = [f"{m} -> {t}" for m, t in KNOWN_DEBT if (m, t) not in seen]
    assert not gone, "KNOWN_DEBT entries that no longer occur (delete them):\n" + "\n".join(gone)


def test_a_planted_upward_import_is_reported():
    text = ("import numpy\n"
            "from contactkit.errors import ContactkitError\n"
            "from contactkit.geometry.transforms import make_pose\n"
            "def late():\n"
            "    from contactkit.train.fit import fit\n"
            "    import importlib\n"
            "    return importlib.import_module('contactkit.pipeline.jobs')\n")
    found = check_source(text, "contactkit.serve.planted", "src/contactkit/serve/planted.py")
    assert [str(v) for v in found] == [
        "src/contactkit/serve/planted.py:5: serve imports train (contactkit.train.fit)",
        "src/contactkit/serve/planted.py:7: serve imports pipeline (contactkit.pipeline.jobs)",
    ]
    # The ground floor imports nothing of the parts; a relative import resolves like any other.
    assert [v.target_part for v in check_source("from contactkit.train import fit\n", "contactkit.checkpoint")] == ["train"]
    assert [v.target for v in check_source("from ..sim import fem_press\n", "contactkit.pipeline.planted")] == [
        "contactkit.sim.fem_press"]
    # The command line may import anything.
    assert check_source("from contactkit.train.fit import fit\nimport contactkit.serve\n", "contactkit.cli.planted") == []


def test_the_docs_mirror_the_table():
    doc = (ROOT / "docs" / "architecture.md").read_text()
    for part, allowed in ALLOWED.items():
        if part in ("ground", "cli"):
            continue
        row = next((ln for ln in doc.splitlines() if ln.startswith(f"| `contactkit.{part}`")), None)
        assert row is not None, f"docs/architecture.md has no row for contactkit.{part}"
        cell = row.split("|")[2]
        assert {w.strip(" `") for w in cell.split(",") if w.strip(" `—-")} == allowed, row
    for module, target in KNOWN_DEBT:
        assert f"`{module}` → `{target}`" in doc, f"docs/architecture.md does not list the debt {module} -> {target}"
    listed = re.findall(r"^- `([\w.]+)` → `([\w.]+)`", doc.split("## Remaining debt", 1)[-1], re.M)
    assert set(listed) == set(KNOWN_DEBT), "docs/architecture.md's remaining debt differs from KNOWN_DEBT"
