"""The codebase's own rules: no path outside the repository, short functions and modules, no import
circle, imports at module level, one public API, ruff clean, docs that build."""

from __future__ import annotations

import ast
import importlib
import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TEXT = (".py", ".md", ".toml", ".cfg", ".txt", ".yml", ".yaml", ".csv", "")
PACKAGES = ("viscoimpact_jax", "fitting")
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 400
# imported where they are used: the optional extras, so that the core installs without them, and
# the two libraries that one method each needs (a figure, a DataFrame), so that a process that
# never draws or tabulates does not pay for their import (docs/devdocs/design-log.md)
OPTIONAL = ("matplotlib", "numpyro", "optimistix", "lammps", "pandas")


def tracked_files():
    out = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    return [ROOT / p for p in out.split()]


def modules() -> dict:
    """Dotted module name -> path, for every module of both packages."""
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _target(importer: str, is_package: bool, node: ast.ImportFrom) -> str | None:
    if not node.level:
        return node.module
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict:
    """Module -> the package modules it imports, with the package ``__init__``s that importing them
    runs (an import of a.b.c runs a.b's ``__init__`` unless the importer is inside a.b)."""
    mods = modules()
    graph = {}
    for name, path in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                target = _target(name, path.name == "__init__.py", node)
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    if sub in mods:
                        deps.add(sub)
                    elif target in mods:
                        deps.add(target)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name in mods}
        implicit = {".".join(d.split(".")[:i]) for d in deps for i in range(1, d.count(".") + 1)}
        implicit = {
            a for a in implicit if a in mods and not (name == a or name.startswith(a + "."))
        }
        graph[name] = (deps | implicit) - {name}
    return graph


def test_no_reference_to_a_path_outside_the_repository():
    """No ``../`` that climbs above the root, and no absolute path of the machine that wrote it."""
    # spelled apart: not a match here
    roots = "|".join("/" + d for d in ("work/", "home/\\w", "Users/\\w"))
    outside = re.compile(r"(?<![\w.])\.\./|" + roots + r"|[A-Z]:\\\\")
    bad = []
    for path in tracked_files():
        if path.suffix not in TEXT or not path.is_file():
            continue
        for i, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
            for m in outside.finditer(line):
                rest = line[m.start() :].split()[0]
                if m.group().startswith("..") and (path.parent / rest).resolve().is_relative_to(
                    ROOT
                ):
                    continue
                bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert not bad, "\n".join(bad)


def code_lines(node) -> int:
    """A function's length: the lines of its body after the docstring. The signature and the
    docstring are its interface (an API function documents each argument), not its size."""
    body = node.body
    has_doc = isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
    first = body[1] if has_doc and len(body) > 1 else body[0]
    return node.end_lineno - first.lineno + 1


def test_no_function_over_80_lines_and_no_module_over_400():
    long_functions, long_modules = [], []
    for name, path in modules().items():
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules.append((name, len(text.splitlines())))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if code_lines(node) > MAX_FUNCTION_LINES:
                    long_functions.append((name, node.name, code_lines(node)))
    assert not long_functions, long_functions
    assert not long_modules, long_modules


def test_the_layout_checks_can_fail(tmp_path):
    """The import-graph walk sees a circle through a package ``__init__`` (as a.x -> b -> b.y ->
    a.x)."""
    graph = {"a.x": {"b.y", "b"}, "b": {"b.y"}, "b.y": {"a.x", "a"}, "a": set()}
    with pytest.raises(AssertionError, match="a.x -> b"):
        _assert_acyclic(graph)


def _assert_acyclic(graph: dict) -> None:
    seen, stack = set(), []

    def visit(node):
        if node in stack:
            raise AssertionError(" -> ".join(stack[stack.index(node) :] + [node]))
        if node not in seen:
            stack.append(node)
            for dep in sorted(graph.get(node, ())):
                visit(dep)
            stack.pop()
            seen.add(node)

    for node in sorted(graph):
        visit(node)


def test_no_import_circle_anywhere():
    """Every import of both packages, at module level or in a function, forms a graph without
    cycles."""
    graph = import_graph()
    assert "fitting.cli" in graph and "viscoimpact_jax._method.numerical" in graph
    _assert_acyclic(graph)


def test_no_circle_between_folders():
    """fitting's folders (``fitting._fit``, ``fitting._solver``, ...) import one way too: the graph
    of module imports, folded onto the folders that hold the modules, has no cycle
    (docs/architecture.md draws them bottom up). viscoimpact_jax's root holds both the equations its
    methods use and the entry points that call them, so it is not folded."""

    def folder(module):
        path = modules()[module]
        return ".".join(path.parent.relative_to(ROOT).parts)

    graph = {}
    for a, deps in import_graph().items():
        if a.startswith("fitting"):
            inside = {folder(b) for b in deps if b.startswith("fitting")}
            graph.setdefault(folder(a), set()).update(inside - {folder(a)})
    assert "fitting._sampling" in graph and "fitting._fit" in graph
    _assert_acyclic(graph)


def test_imports_at_module_level_except_optional_extras():
    """An import inside a function is one of an optional extra, with a comment on its line or above
    its block of imports that says why."""
    bad = []
    for name, path in modules().items():
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for sub in ast.walk(node):
                if not isinstance(sub, (ast.Import, ast.ImportFrom)):
                    continue
                if isinstance(sub, ast.Import):
                    roots = [a.name for a in sub.names]
                else:
                    roots = [sub.module or ""] if sub.level == 0 else ["."]
                optional = all(r.split(".")[0] in OPTIONAL for r in roots)
                above = sub.lineno - 2  # the comment may head a block of such imports
                while lines[above].strip().startswith(("import ", "from ")):
                    above -= 1
                commented = "#" in lines[sub.lineno - 1] or lines[above].strip().startswith("#")
                if not (optional and commented):
                    bad.append(f"{name}:{sub.lineno}: {ast.unparse(sub)}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", PACKAGES)
def test_public_api_is_all_and_imports(package):
    """Each package's public API is its ``__all__``: every name imports, nothing public is left out
    of it, and docs/api.md documents each."""
    module = importlib.import_module(package)
    public = {
        n
        for n in vars(module)
        if not n.startswith("_") and not isinstance(getattr(module, n), type(os))
    }
    public |= {"__version__"} & set(vars(module))
    assert sorted(module.__all__) == sorted(set(module.__all__)), "a name twice in __all__"
    assert public - {"annotations"} == set(module.__all__), public ^ set(module.__all__)
    for name in module.__all__:
        assert getattr(module, name) is not None
    api = (ROOT / "docs" / "api.md").read_text()
    undocumented = [
        n
        for n in module.__all__
        if n != "__version__"
        and f"::: {package}.{n}\n" not in api
        and f"`{package}.{n}`" not in api
    ]
    assert not undocumented, undocumented


def test_ruff_format_and_lint_are_clean():
    """ruff (configured in pyproject.toml: line length 100) formats and lints the packages, tests,
    benchmarks and scripts without a change or a finding."""
    paths = ["viscoimpact_jax", "fitting", "tests", "benchmarks", "scripts", "data"]
    lint = subprocess.run(
        [sys.executable, "-m", "ruff", "check", *paths], cwd=ROOT, capture_output=True, text=True
    )
    assert lint.returncode == 0, lint.stdout[-3000:] + lint.stderr
    fmt = subprocess.run(
        [sys.executable, "-m", "ruff", "format", "--check", *paths],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert fmt.returncode == 0, fmt.stdout[-3000:] + fmt.stderr


def test_docs_build_strict(tmp_path):
    """The API reference and the pages build with mkdocs --strict: a broken docstring or link fails
    here."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    p = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert (tmp_path / "site" / "api" / "index.html").read_text().count("fit") > 10
