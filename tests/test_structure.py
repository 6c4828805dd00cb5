"""The package's shape: imports run one way (no cycle between modules, lazy imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "datasetequity"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _resolve(current: str, is_package: bool, node) -> list[str]:
    """The package modules an import statement loads (relative and absolute)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if alias.name.startswith("datasetequity")]
    if node.level:
        base = current.split(".")
        if not is_package:
            base = base[:-1]
        base = base[: len(base) - (node.level - 1)]
        module = ".".join(base + ([node.module] if node.module else []))
    else:
        module = node.module or ""
    if not module.startswith("datasetequity"):
        return []
    return [module] + [f"{module}.{alias.name}" for alias in node.names]


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _resolve(name, path.name == "__init__.py", node):
                    if target in modules and target != name:
                        graph[name].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []
    counter = [0]

    def visit(node):
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in graph:
        if node not in index:
            visit(node)
    return found


def _package_inits(graph):
    return {name for name in graph if (PACKAGE.parent / name.replace(".", "/") / "__init__.py").is_file()}


def module_graph() -> dict[str, set[str]]:
    """Module -> the modules importing it loads. Importing a package runs its ``__init__``,
    which imports its modules: an edge to another package's ``__init__`` becomes edges to
    what that ``__init__`` loads. A module's own ancestors' ``__init__`` always runs before
    it, so edges to them are not edges of the graph."""
    graph = import_graph()
    inits = _package_inits(graph)

    def ancestors(name):
        parts = name.split(".")
        return {".".join(parts[:k]) for k in range(1, len(parts))}

    def loads(name, seen):
        out = set()
        for target in graph[name]:
            if target in ancestors(name) or target in seen:
                continue
            if target in inits:
                out |= loads(target, seen | {target}) | {target}
            else:
                out.add(target)
        return out

    return {name: {t for t in loads(name, {name}) if t not in inits} for name in graph if name not in inits}


def test_no_import_cycle_between_modules():
    assert _cycles(module_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_imports_run_pipeline_to_engines_to_embedding_decode_store():
    graph = module_graph()
    below_engines = [m for m in graph if m.startswith(("datasetequity.embedding", "datasetequity.image_decode", "datasetequity.store"))]
    for module in below_engines:
        assert not any(t.startswith("datasetequity.engines") for t in graph[module]), module
    for module in (m for m in graph if m.startswith("datasetequity.engines")):
        assert not any(t.startswith("datasetequity.pipeline") for t in graph[module]), module


def test_private_helpers_are_not_imported_across_modules():
    modules = _modules()
    offenders = []
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module not in (None, "__future__"):
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        target = _resolve(name, path.name == "__init__.py", node)[0]
                        offenders.append(f"{name} imports {alias.name} from {target}")
    assert offenders == []


MAX_MODULE_LINES, MAX_FUNCTION_LINES = 500, 80


def test_no_module_over_500_lines_and_no_function_over_80():
    over = {}
    for name, path in _modules().items():
        text = path.read_text(encoding="utf-8")
        if len(text.splitlines()) > MAX_MODULE_LINES:
            over[name] = len(text.splitlines())
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES:
                over[f"{name}.{node.name}"] = node.end_lineno - node.lineno + 1
    assert over == {}, f"over {MAX_MODULE_LINES} lines a module or {MAX_FUNCTION_LINES} a function (name: lines): {over}"


def test_no_argparse_private_api():
    """argparse's underscored names (``_actions``, ``_StoreTrueAction``, ...) change between Python
    releases; the command line keeps its own record of its options (cli/parser.py OptionsParser)."""
    import re

    offenders = [f"{path.relative_to(PACKAGE)}:{number}" for path in sorted(PACKAGE.rglob("*.py"))
                 for number, line in enumerate(path.read_text().splitlines(), start=1)
                 if re.search(r"\._actions\b|\._action_groups\b|\._group_actions\b|argparse\._[A-Za-z]", line)]
    assert not offenders, offenders


def test_every_registry_is_one_registry_type_and_takes_entries_only_through_register():
    """Estimators, embedding models, sources, engines and exports: one Registry type each, a
    read-only mapping; an entry added outside register() fails, and so does a silent overwrite."""
    import pytest

    import datasetequity.embedding as embedding
    import datasetequity.engines as engines
    import datasetequity.likelihood_estimators as estimators
    import datasetequity.export as export
    import datasetequity.sources as sources
    from datasetequity._registry import Registry

    registries = {estimators: estimators.ESTIMATORS, embedding: embedding.EMBEDDINGS, sources: sources.SOURCES,
                  engines: engines.ENGINES, export: export.EXPORTERS}
    for module, registry in registries.items():
        assert type(registry) is Registry, module.__name__
        assert module.available() and set(module.available()) <= set(registry) | {f"{p}:<name>" for p in embedding.EMBEDDING_PREFIXES}
        name = next(iter(registry))
        with pytest.raises(TypeError):
            registry["added-by-hand"] = registry[name]  # a Registry has no item assignment
        with pytest.raises(ValueError, match=f"{registry.kind} {name!r} is already registered"):
            registry.register(name, registry[name])
        assert "added-by-hand" not in registry
    # and no module reaches past register(): the entries are written in _registry.py only
    for path in PACKAGE.rglob("*.py"):
        if path.name != "_registry.py":
            assert "._registered" not in path.read_text(encoding="utf-8"), path


def test_the_old_module_name_of_the_likelihood_estimators_still_imports_and_warns():
    import importlib
    import sys

    import pytest

    import datasetequity.likelihood_estimators as current

    sys.modules.pop("datasetequity.estimators", None)
    with pytest.warns(DeprecationWarning, match="datasetequity.estimators is now datasetequity.likelihood_estimators"):
        old = importlib.import_module("datasetequity.estimators")
    assert old.ESTIMATORS is current.ESTIMATORS and old.every_likelihood is current.every_likelihood


def test_the_old_module_name_of_the_object_likelihoods_still_imports_and_warns():
    import importlib
    import sys

    import pytest

    import datasetequity.object_likelihoods as current

    sys.modules.pop("datasetequity.objects", None)
    with pytest.warns(DeprecationWarning, match="datasetequity.objects is now datasetequity.object_likelihoods"):
        old = importlib.import_module("datasetequity.objects")
    assert old.class_likelihoods is current.class_likelihoods and old.frame_summary is current.frame_summary

