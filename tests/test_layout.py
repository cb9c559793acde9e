"""The package's layout rules (docs/design.md §5), read from the code's own imports.

- no import circles among the package's modules;
- the core (`rllib_depo` outside `rllib_depo/tools`) never imports the workflow tools;
- `rllib_depo/names.py` imports the standard library only;
- the tools' plotting imports neither Ray nor torch, and imports on a machine without them.
"""

import ast
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "rllib_depo")


def _modules():
    """Module name -> file of every module of the package."""
    out = {}
    for folder, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3].replace(os.sep, ".")
                out[rel[: -len(".__init__")] if rel.endswith(".__init__") else rel] = os.path.join(
                    folder, f
                )
    return out


def _imports(path):
    """Every module a file imports (top level or inside functions), as absolute names."""
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def _package_graph():
    modules = _modules()
    return {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}


def test_no_import_circles():
    graph = _package_graph()
    # The package face and `python -m` entry import everything by design; a circle
    # through them is not one between the modules.
    skip = {"rllib_depo", "rllib_depo.__main__", "rllib_depo.tools"}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph[m] - skip):
            if state.get(n) == "open":
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(n) :] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(set(graph) - skip):
        if m not in state:
            visit(m)


def test_the_core_never_imports_the_workflow_tools():
    graph = _package_graph()
    core = [m for m in graph if not m.startswith("rllib_depo.tools") and m != "rllib_depo.__main__"]
    offenders = {m: sorted(i for i in graph[m] if i.startswith("rllib_depo.tools")) for m in core}
    assert not {m: i for m, i in offenders.items() if i}, offenders


def test_shared_names_import_the_standard_library_only():
    imported = {i.split(".")[0] for i in _imports(os.path.join(PACKAGE, "names.py"))}
    assert imported <= set(sys.stdlib_module_names), imported - set(sys.stdlib_module_names)


def test_plotting_imports_without_ray_or_torch():
    """On a machine without Ray and torch (the imports made to fail), plotting imports."""
    code = (
        "import sys\n"
        "for name in ('ray', 'torch'):\n"
        "    sys.modules[name] = None  # import fails as if not installed\n"
        "import rllib_depo.tools.plotting as p\n"
        "assert 'ray' not in {m.split('.')[0] for m in sys.modules if sys.modules[m] is not None}\n"
        "print(p.plot_results.__name__)\n"
    )
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120
    )
    assert proc.returncode == 0 and "plot_results" in proc.stdout, proc.stderr[-3000:]
