"""The package's import structure: no cycle, and layers that point one way (data -> models/losses ->
train | inference -> eval -> study -> cli; infra below all, pnp and deploy below inference). Imports under ``if TYPE_CHECKING:`` are typing only and skipped."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "distillpose_jax"


def module_names():
    names = {}
    for p in PACKAGE.rglob("*.py"):
        parts = p.relative_to(PACKAGE.parent).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return names


def imports_of(path: Path, names) -> set[str]:
    """The package modules ``path`` imports, at any depth of the file; ``from pkg import sub`` names the
    submodule when there is one."""
    found = set()

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node):
            test = node.test
            if getattr(test, "id", None) == "TYPE_CHECKING" or getattr(test, "attr", None) == "TYPE_CHECKING":
                for child in node.orelse:
                    self.visit(child)
                return
            self.generic_visit(node)

        def visit_Import(self, node):
            found.update(a.name for a in node.names if a.name in names)

        def visit_ImportFrom(self, node):
            if node.module in names:
                found.update(f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in names else node.module
                             for a in node.names)

    Visitor().visit(ast.parse(path.read_text()))
    return found


@pytest.fixture(scope="module")
def graph():
    names = module_names()
    return {m: imports_of(p, names) - {m} for m, p in names.items()}


def find_cycle(graph):
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state and (cycle := visit(n)):
                return cycle
        state[m] = "done"
        stack.pop()
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle(graph):
    assert find_cycle(graph) is None


def _within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


# (who, what it must never import)
FORBIDDEN = [
    (("distillpose_jax.infra", "distillpose_jax.poses"), tuple(f"distillpose_jax.{m}" for m in (
        "data", "models", "losses", "geometry", "pnp", "train", "inference", "deploy", "eval", "study", "cli",
        "config", "workdir", "checkpoint", "poses"))),
    (("distillpose_jax.data",), ("distillpose_jax.models", "distillpose_jax.losses", "distillpose_jax.train",
                                 "distillpose_jax.inference", "distillpose_jax.eval", "distillpose_jax.study",
                                 "distillpose_jax.cli")),
    (("distillpose_jax.models", "distillpose_jax.losses"), ("distillpose_jax.train", "distillpose_jax.inference",
                                                              "distillpose_jax.eval", "distillpose_jax.study",
                                                              "distillpose_jax.cli")),
    (("distillpose_jax.pnp",), ("distillpose_jax.geometry", "distillpose_jax.models", "distillpose_jax.losses",
                                "distillpose_jax.train", "distillpose_jax.inference", "distillpose_jax.eval",
                                "distillpose_jax.study", "distillpose_jax.cli", "distillpose_jax.data.pipeline",
                                "distillpose_jax.data.mining", "distillpose_jax.data.pairs")),
    (("distillpose_jax.deploy",), ("distillpose_jax.inference", "distillpose_jax.train", "distillpose_jax.data.pipeline",
                                   "distillpose_jax.eval", "distillpose_jax.study", "distillpose_jax.cli")),
    (("distillpose_jax.inference",), ("distillpose_jax.train", "distillpose_jax.data.pipeline", "distillpose_jax.eval",
                                      "distillpose_jax.study", "distillpose_jax.cli")),
    (("distillpose_jax.train",), ("distillpose_jax.inference", "distillpose_jax.eval", "distillpose_jax.study",
                                  "distillpose_jax.cli")),
    (("distillpose_jax.eval",), ("distillpose_jax.train", "distillpose_jax.study", "distillpose_jax.cli")),
    (("distillpose_jax.study",), ("distillpose_jax.cli",)),
]


@pytest.mark.parametrize("who,forbidden", FORBIDDEN, ids=lambda x: x[0] if isinstance(x, tuple) else x)
def test_layers_point_one_way(graph, who, forbidden):
    wrong = sorted(f"{m} imports {n}" for m, deps in graph.items() if _within(m, who) for n in deps
                   if _within(n, forbidden))
    assert not wrong, wrong


def test_the_geometric_path_imports_without_jax():
    """``distillpose_jax.pnp`` (and the reader it needs) with JAX and its libraries unimportable: the ONNX Runtime
    script and a database without a model run it where JAX is not installed."""
    import subprocess
    import sys

    code = ("import sys\n"
            "for m in ('jax', 'jaxlib', 'flax', 'optax', 'orbax', 'chex'): sys.modules[m] = None\n"
            "from distillpose_jax.pnp import features, index, settings, solve, triangulation, vocabulary\n"
            "print(solve.PnPSettings().check().ransac)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "usac", r.stderr[-2000:]
