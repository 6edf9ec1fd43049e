"""The layer rules of docs/architecture.md, checked by reading every module's imports.

Lazy imports inside functions count as much as top-level ones: a layer crossing is a
dependency wherever the import statement stands.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: source folder -> its package name once installed (setup.cfg package_dir)
FOLDERS = {"formats": "hhcctl.formats", "pipelines": "hhcctl.pipelines", "hil": "hhcctl.hil",
           "hhcctl": "hhcctl"}

#: package prefix -> prefixes it must never import
FORBIDDEN = {
    "hhcctl.formats": ("hhcctl.pipelines", "hhcctl.hil", "hhcctl.cli", "hhcctl.loop",
                       "hhcctl.reporting", "hhcctl.campaign"),
    "hhcctl.pipelines": ("hhcctl.hil", "hhcctl.cli", "hhcctl.loop", "hhcctl.reporting",
                         "hhcctl.campaign"),
    "hhcctl.hil": ("hhcctl.cli", "hhcctl.loop", "hhcctl.reporting", "hhcctl.campaign",
                   "hhcctl.live"),
    "hhcctl.reporting": ("hhcctl.cli",),
    "hhcctl.loop.semi_closed": ("hhcctl.cli", "hhcctl.reporting", "hhcctl.live"),
    "hhcctl.loop": ("hhcctl.cli",),
    # the live view observes the rig and the loop through callbacks: it imports neither
    # the loop nor the CLI, and the rig and the loop never import it
    "hhcctl.live": ("hhcctl.cli", "hhcctl.loop", "hhcctl.reporting", "hhcctl.campaign"),
}

#: the package root: below every layer, imports none of them
ROOT_MODULES = ("hhcctl.errors", "hhcctl.atomic_files", "hhcctl.controls", "hhcctl.journal",
                "hhcctl.input_files", "hhcctl.labels")


def _modules():
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            yield ".".join([package, *parts]), path


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{alias.name}" for alias in node.names)
    return out


MODULES = dict(_modules())


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_modules_were_found():
    assert "hhcctl.formats.tedas" in MODULES and "hhcctl.cli.group" in MODULES
    assert "hhcctl.controls" in MODULES and "hhcctl.journal" in MODULES


#: crossings being removed by a change in flight (none may be added)
KNOWN: dict = {}


@pytest.mark.parametrize("module", [pytest.param(m, marks=pytest.mark.xfail(
    reason=KNOWN[m], strict=True)) if m in KNOWN else m for m in sorted(MODULES)])
def test_layer_rules(module):
    imports = _imports(MODULES[module])
    for layer, banned in FORBIDDEN.items():
        if not _within(module, layer):
            continue
        bad = sorted(i for i in imports for b in banned if _within(i, b))
        assert not bad, f"{module} ({layer}) imports {bad}"
    if module in ROOT_MODULES:
        layers = ("hhcctl.formats", "hhcctl.pipelines", "hhcctl.hil", "hhcctl.cli",
                  "hhcctl.loop", "hhcctl.reporting", "hhcctl.campaign")
        bad = sorted(i for i in imports for b in layers if _within(i, b))
        assert not bad, f"the root module {module} imports {bad}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_only_the_cli_imports_click(module):
    if _within(module, "hhcctl.cli"):
        return
    clicky = sorted(i for i in _imports(MODULES[module]) if _within(i, "click"))
    assert not clicky, f"{module} imports {clicky}: only hhcctl.cli may"


def test_the_rules_catch_a_crossing(tmp_path):
    """The checker itself: a formats module that imports pipelines is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from hhcctl.pipelines.harmonics import check_orders\n")
    assert any(_within(i, "hhcctl.pipelines") for i in _imports(bad))
