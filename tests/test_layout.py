"""The codebase's own rules: no path outside the repository, short functions, no import circle in fitting."""

from __future__ import annotations

import ast
import pathlib
import re
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
TEXT = (".py", ".md", ".toml", ".cfg", ".txt", ".yml", ".yaml", ".csv", "")


def tracked_files():
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / p for p in out.split()]


def test_no_reference_to_a_path_outside_the_repository():
    """No ``../`` that climbs above the root, and no absolute path of the machine that wrote it."""
    roots = "|".join("/" + d for d in ("work/", "home/\\w", "Users/\\w"))  # spelled apart: not a match here
    outside = re.compile(r"(?<![\w.])\.\./|" + roots + r"|[A-Z]:\\\\")
    bad = []
    for path in tracked_files():
        if path.suffix not in TEXT or not path.is_file():
            continue
        for i, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
            for m in outside.finditer(line):
                if m.group().startswith("..") and (path.parent / line[m.start():].split()[0]).resolve().is_relative_to(ROOT):
                    continue
                bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert not bad, "\n".join(bad)


def _functions(package):
    for f in sorted((ROOT / package).glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f.name, node.name, node.end_lineno - node.lineno + 1


def test_no_function_longer_than_80_lines_and_fit_at_most_60():
    long = [(f, n, k) for pkg in ("fitting", "viscoimpact_jax") for f, n, k in _functions(pkg) if k > 80]
    assert not long, long
    (fit_lines,) = [k for f, n, k in _functions("fitting") if f == "_fit.py" and n == "fit"]
    assert fit_lines <= 60, fit_lines


def test_no_import_circle_in_fitting():
    """Module-level and function-level imports of fitting's own modules form a graph without cycles."""
    graph = {}
    for f in (ROOT / "fitting").glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                names = [node.module] if node.module else [a.name for a in node.names]
                deps |= {n.split(".")[0] for n in names}
        graph[f.stem] = deps & {p.stem for p in (ROOT / "fitting").glob("*.py")}
    graph["__init__"] = set()  # the package's re-exports are its leaves' public face, imported by nobody here
    seen, stack = set(), []

    def visit(node):
        if node in stack:
            raise AssertionError(" -> ".join(stack[stack.index(node):] + [node]))
        if node in seen:
            return
        stack.append(node)
        for d in graph.get(node, ()):
            visit(d)
        stack.pop()
        seen.add(node)

    for node in graph:
        visit(node)


def test_docs_build_strict(tmp_path):
    """The API reference and the pages build with mkdocs --strict: a broken docstring or link fails here."""
    import os
    import sys

    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    p = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    assert (tmp_path / "site" / "api" / "index.html").read_text().count("fit") > 10
