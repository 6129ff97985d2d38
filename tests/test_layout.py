"""The layout contract (issue 18): what ``import thermo_distill`` loads, the reference application's import graph,
module sizes, no path edits, and thin scripts that keep every command working."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
HEAVY = ("timm", "safetensors", "cv2", "PIL", "transformers", "matplotlib", "yaml", "lightning", "onnx")


def _modules(folder: Path) -> dict[str, Path]:
    """Dotted module name (as a script in ``folder`` imports it) -> file, for every .py under ``folder``."""
    out = {}
    for path in folder.rglob("*.py"):
        parts = path.relative_to(folder).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``path`` imports, at top level or inside functions (lazy imports count)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module in known:
                found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in known)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name in known)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    cycles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    return cycles


def test_import_thermo_distill_loads_no_optional_dependency() -> None:
    code = (
        "import sys, thermo_distill, thermo_distill.functional, thermo_distill.metrics; "
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "", f"import thermo_distill loaded {out.stdout.strip()}"


def test_the_weight_loader_is_in_the_package_and_not_imported_by_it() -> None:
    code = (
        "import sys, thermo_distill; assert 'thermo_distill.weights' not in sys.modules; "
        "from thermo_distill.weights import load_encoder_weights, EncoderLoadReport, WeightsError; "
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT / "tests")
    assert out.stdout.strip() == "", f"thermo_distill.weights loaded {out.stdout.strip()} at import"


def test_examples_have_no_import_cycle_and_no_script_is_imported() -> None:
    modules = _modules(EXAMPLES)
    graph = {name: _imports(path, set(modules)) for name, path in modules.items()}
    assert "rgbhs.run" in graph and "rgbhs.train" in graph  # the graph is really the package's
    assert _cycles(graph) == []
    scripts = {name for name in modules if "." not in name and name != "rgbhs"}
    importers = {name: sorted(deps & scripts) for name, deps in graph.items() if deps & scripts}
    assert importers == {}, f"modules importing a script: {importers}"
    tests_and_benchmarks = {p.stem: p for p in [*(ROOT / "tests").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")]}
    for name, path in tests_and_benchmarks.items():
        assert not (_imports(path, scripts - {"quickstart", "lightning_rgbhs"})), f"{name} imports a script"


def test_graph_check_finds_a_cycle() -> None:
    """The cycle finder itself: a -> b -> a is reported (so an empty answer above means something)."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b", "a"]]


@pytest.mark.parametrize("folder", ["examples/rgbhs", "thermo_distill"])
def test_no_module_is_a_second_application(folder: str) -> None:
    sizes = {p.relative_to(ROOT).as_posix(): len(p.read_text().splitlines()) for p in (ROOT / folder).rglob("*.py")}
    limit = 420 if folder == "examples/rgbhs" else 1000  # ~400 lines a module in the application
    assert {k: v for k, v in sizes.items() if v > limit} == {}


def test_no_sys_path_edits_in_tests_and_at_most_one_place_in_benchmarks() -> None:
    def edits(path: Path) -> int:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        return sum(
            1
            for node in ast.walk(tree)
            if isinstance(node, ast.Attribute)
            and node.attr in ("insert", "append")
            and ast.unparse(node.value) == "sys.path"
        )

    assert {p.name: edits(p) for p in (ROOT / "tests").glob("*.py") if edits(p)} == {}
    assert {p.name: edits(p) for p in EXAMPLES.rglob("*.py") if edits(p)} == {}
    assert {p.name: edits(p) for p in (ROOT / "benchmarks").glob("*.py") if edits(p)} == {"_examples.py": 1}


@pytest.mark.slow  # a Python process a script, each importing torch
@pytest.mark.parametrize(
    "script", ["train_ms2.py", "predict.py", "export.py", "pretrain_teacher.py", "synthetic_ms2.py"]
)
def test_scripts_are_thin_and_answer_help(script: str) -> None:
    path = EXAMPLES / script
    assert len(path.read_text().splitlines()) <= 40
    out = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout
