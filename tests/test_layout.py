"""The package's rooms and their arrows: no import circle between modules, and every import points
down the layers below (a room may import its own layer or lower ones, never a higher one).

Both module-level and function-level imports count: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "convitac"

# Lowest first. A module's layer is that of the longest prefix listed.
LAYERS = [
    [
        "convitac.version",
        "convitac.errors",
        "convitac.registry",
        "convitac.config",
        "convitac.progress",
    ],
    [
        "convitac.data.labels",
        "convitac.data.sample",
        "convitac.data.decode",
        "convitac.data.splits",
        "convitac.data.transforms",
        "convitac.data.preprocess",
        "convitac.data.loader",
        "convitac.losses",
        "convitac.viz",
    ],
    ["convitac.data.formats", "convitac.data.worlds", "convitac.models"],
    ["convitac.data.real"],
    ["convitac.data"],  # the package __init__ (the dataset registry), tasks, verify
    ["convitac.engine"],
    ["convitac.explain", "convitac.deploy", "convitac.experiments"],
    ["convitac.cli", "convitac.__main__"],
    ["convitac"],  # the package __init__: the public API, which may reach anything
]


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports() -> dict[str, set[str]]:
    """Module -> the convitac modules it imports (``from a import b`` counts ``a.b`` if a module)."""
    mods = {module_name(p): p for p in SRC.rglob("*.py")}
    out: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("convitac")}
            elif (
                isinstance(node, ast.ImportFrom)
                and node.module
                and node.module.startswith("convitac")
            ):
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    deps.add(full if full in mods else node.module)
        out[name] = {d for d in deps if d in mods and d != name}
    return out


def layer(name: str) -> int:
    best, depth = None, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > depth:
                best, depth = i, len(p)
    assert best is not None, f"{name} is in no layer: add it to LAYERS"
    return best


def test_every_import_points_down_or_sideways():
    upward = [
        f"{a} (layer {layer(a)}) imports {b} (layer {layer(b)})"
        for a, deps in imports().items()
        for b in deps
        if layer(b) > layer(a)
        and not a.startswith(b + ".")  # a submodule runs its package's __init__ anyway
    ]
    assert not upward, "imports that point up:\n" + "\n".join(sorted(upward))


def test_no_import_circle_between_modules():
    graph = imports()
    # A package's __init__ re-exporting its submodules is not a circle with them.
    graph = {
        a: {b for b in deps if not b.startswith(a + ".") and not a.startswith(b + ".")}
        for a, deps in graph.items()
    }
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append([*stack[stack.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)
