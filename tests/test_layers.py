"""The layers a newcomer can see, enforced: who may import whom, no import circles, bpy-free and torch-free layers.

The static part reads every module's imports (module-level and inside functions, since a
lazy import is still a dependency) and checks them against the layer order below; the
dynamic part imports the format layer in an interpreter where both bpy and torch fail.
"""

import ast
import os
from pathlib import Path

from conftest import REPO, run_python

PACKAGE = "ssnrb"
# lower layers first; a module may import its own layer and those before it, never one after
ML_LAYERS = (("ssnrb.formats", "ssnrb.errors", "ssnrb.vocabulary"),
             ("ssnrb.image_space",),
             ("ssnrb.ml.data", "ssnrb.ml.image", "ssnrb.ml.device"),
             ("ssnrb.ml.refraction",),
             ("ssnrb.ml.models",),
             ("ssnrb.ml.eval", "ssnrb.ml.deploy"),
             ("ssnrb.ml.train",))
BLENDER_SIDE = ("ssnrb.ssnrb_addon", "ssnrb.operators", "ssnrb.panels")
CORE, UI = ("ssnrb.ssnrb_addon",), ("ssnrb.operators", "ssnrb.panels")
# bench/ is in the graph (its circles count) but outside the product: nothing else may import it
EXCLUDED_PARTS = {".venv", ".venv-blender45", "wheels", "tests", "__pycache__", "build", "dist", "work", "results"}


def _modules() -> dict[str, Path]:
    modules = {}
    paths = []
    for folder, subfolders, files in os.walk(REPO):  # excluded folders are never entered (bench/work churns)
        subfolders[:] = sorted(name for name in subfolders if name not in EXCLUDED_PARTS and name != ".git")
        paths += [Path(folder) / name for name in sorted(files) if name.endswith(".py")]
    for path in paths:
        relative = path.relative_to(REPO)
        parts = list(relative.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join([PACKAGE] + parts)] = path
    return modules


def _import_targets(module: str, path: Path):
    """(line, dotted name, whether it is the ``from X`` part) of every import, relative ones made absolute."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, False
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            for alias in node.names:
                yield node.lineno, f"{stem}.{alias.name}", False
            yield node.lineno, stem, True


def _imports(module: str, path: Path, known: set[str]) -> set[str]:
    """Every ssnrb module that ``module`` imports, resolved to the deepest known module name."""
    found = set()
    for _, target, _ in _import_targets(module, path):
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target.startswith(PACKAGE + ".") and target != module:
            found.add(target)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    graph = {name: _imports(name, path, known) for name, path in modules.items()}
    # a package's __init__ is imported on the way to its modules: that edge is no dependency of the importer
    return {name: {t for t in targets if not name.startswith(t + ".")} for name, targets in graph.items()}


def _layer(module: str) -> int | None:
    for rank, layer in enumerate(ML_LAYERS):
        if any(module == prefix or module.startswith(prefix + ".") for prefix in layer):
            return rank
    return None


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out, counter = {}, {}, [], set(), [], [0]

    def visit(node):
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return out


def test_the_import_graph_sees_every_layer():
    graph = _graph()
    assert {"ssnrb.formats.contract", "ssnrb.ml.train.loop", "ssnrb.ssnrb_addon.dataset_export", "ssnrb.cli"} <= set(graph)
    assert "ssnrb.formats.contract" in graph["ssnrb.ml.data.refraction_frames"]  # the reader sees relative imports
    assert "ssnrb.ml.train.loop" in graph["ssnrb.ml.train.train_generator"]
    assert {"ssnrb.bench.stability", "ssnrb.bench.eevee_sweep", "ssnrb.bench.render_baselines"} <= set(graph)


def test_no_import_circles():
    assert _cycles(_graph()) == []


def test_bench_is_in_the_graph_and_has_no_circles():
    graph = _graph()
    bench = {name: targets for name, targets in graph.items() if name.startswith("ssnrb.bench")}
    assert len(bench) >= 20
    assert [cycle for cycle in _cycles(graph) if any(m.startswith("ssnrb.bench") for m in cycle)] == []


def test_nothing_outside_bench_imports_bench():
    """Benchmarks stand on the package, never under it: tests and the product share scenes through
    ssnrb_addon/scenes/, and commands.py reaches a bench only by name when `ssnrb bench` runs."""
    wrong = [(module, target) for module, targets in _graph().items() if not module.startswith("ssnrb.bench")
             for target in targets if target.startswith("ssnrb.bench")]
    assert wrong == []


def test_cycle_finder_finds_a_planted_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]


def test_lower_layers_never_import_higher_ones():
    wrong = [(module, target) for module, targets in _graph().items() for target in targets
             if _layer(module) is not None and _layer(target) is not None and _layer(target) > _layer(module)]
    assert wrong == []


def test_ml_and_the_format_layer_never_import_the_blender_side():
    graph = _graph()
    wrong = [(module, target) for module, targets in graph.items() if _layer(module) is not None
             for target in targets if target.startswith(BLENDER_SIDE) or target.startswith("ssnrb.cli")]
    assert wrong == []


def test_the_blender_side_never_imports_ml():
    """ssnrb_addon, operators and panels run in a stock Blender: no torch, so no ml/ (it needs torch)."""
    graph = _graph()
    wrong = [(module, target) for module, targets in graph.items() if module.startswith(BLENDER_SIDE)
             for target in targets if target.startswith("ssnrb.ml")]
    assert wrong == []


def test_the_core_never_imports_the_ui():
    """ssnrb_addon is the core: operators and panels are built on it and the root registers both."""
    graph = _graph()
    wrong = [(module, target) for module, targets in graph.items() if module.startswith(CORE)
             for target in targets if target.startswith(UI)]
    assert wrong == []


def test_the_blender_side_never_reaches_for_the_package_root():
    """The root's register() passes the package's name and folder in (ssnrb_addon/package_root.py):
    no `from .. import __package__` (or anything else of the root's __init__) below it."""
    modules = _modules()
    known = set(modules)
    wrong = []
    for module, path in modules.items():
        if not module.startswith(BLENDER_SIDE):
            continue
        for line, target, is_stem in _import_targets(module, path):
            while not is_stem and target and target not in known:
                target = target.rpartition(".")[0]
            if not is_stem and target == PACKAGE:  # `from .. import name` where name is no submodule
                wrong.append(f"{path.relative_to(REPO)}:{line}")
    assert wrong == []


def test_the_format_layer_names_neither_bpy_nor_torch_even_lazily():
    """An import inside a function still ties formats/ (or image_space/, the prior both sides run) to torch;
    the dynamic test below would not see it."""
    wrong = [f"{path.relative_to(REPO)}:{line} {target}" for module, path in _modules().items()
             if module.startswith(("ssnrb.formats", "ssnrb.image_space"))
             for line, target, _ in _import_targets(module, path)
             if target.split(".")[0] in ("bpy", "torch", "mathutils", "bmesh")]
    assert wrong == []


def test_the_format_layer_imports_with_neither_bpy_nor_torch():
    code = """
import importlib, pkgutil, sys
class Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('bpy', 'torch', 'mathutils', 'bmesh'):
            raise ImportError(name + ' is blocked in this test')
sys.meta_path.insert(0, Blocked())
import ssnrb.formats, ssnrb.image_space, ssnrb.vocabulary, ssnrb.errors
names = [m.name for m in pkgutil.walk_packages(ssnrb.formats.__path__, 'ssnrb.formats.')]
names += [m.name for m in pkgutil.walk_packages(ssnrb.image_space.__path__, 'ssnrb.image_space.')]
for name in names:
    importlib.import_module(name)
assert 'torch' not in sys.modules and 'bpy' not in sys.modules
print('IMPORTED', len(names))
"""
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr
    assert "IMPORTED" in proc.stdout and int(proc.stdout.split()[-1]) >= 8
