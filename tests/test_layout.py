"""The package's shape, read from its source: every module imports only its own layer or the
layers below it (README, "What is where"), no module imports itself back through a circle, no
module is over MAX_LINES, and only ``platform`` asks JAX for its default backend."""

import ast
import pathlib

import mpvic_jax

PACKAGE = pathlib.Path(mpvic_jax.__file__).resolve().parent
# Lowest first; a module may import its own layer and those before it.
LAYERS = ("base", "sim", "model", "data", "planning", "tasks", "baselines", "franka", "jobs",
          "command line")
# mpvic_jax/<name>.py: python -m mpvic_jax.<name>, and the flag groups they share
COMMANDS = ("explore", "evaluate", "compare", "deploy", "flags")
MAX_LINES = 450


def module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> str:
  parts = module.split(".")[1:]
  if not parts:
    return "base"
  if len(parts) == 1 and parts[0] in COMMANDS:
    return "command line"
  return parts[0] if parts[0] in LAYERS else "base"


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _type_checking_only(node: ast.AST) -> bool:
  return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports(path: pathlib.Path) -> set[str]:
  """The package's modules that ``path`` imports at run time (``if TYPE_CHECKING:`` blocks
  left out: they only name types)."""
  found = set()

  def visit(node):
    for child in ast.iter_child_nodes(node):
      if _type_checking_only(child):
        continue
      if isinstance(child, ast.Import):
        found.update(a.name for a in child.names if a.name.startswith("mpvic_jax"))
      elif isinstance(child, ast.ImportFrom) and (child.module or "").startswith("mpvic_jax"):
        for alias in child.names:  # `from mpvic_jax.x import y`: y a module, or a name in x
          full = f"{child.module}.{alias.name}"
          found.add(full if full in MODULES else child.module)
      visit(child)

  visit(ast.parse(path.read_text()))
  return found


GRAPH = {name: imports(path) - {name} for name, path in MODULES.items()}


def test_the_layers_are_what_the_readme_lists():
  assert {layer(m) for m in MODULES} == set(LAYERS)


def upward(graph: dict[str, set[str]]) -> list[str]:
  return [f"{m} ({layer(m)}) imports {i} ({layer(i)})" for m, targets in sorted(graph.items())
          for i in sorted(targets) if LAYERS.index(layer(i)) > LAYERS.index(layer(m))]


def circles(graph: dict[str, set[str]]) -> list[str]:
  """Import circles of ``graph``; a package's ``__init__`` importing its own modules is none."""
  edges = {m: {i for i in targets if not (i in MODULES and MODULES[i].name == "__init__.py"
                                          and m.startswith(i + "."))}
           for m, targets in graph.items()}
  done, stack, found = set(), [], []

  def walk(node):
    if node in stack:
      found.append(" -> ".join(stack[stack.index(node):] + [node]))
      return
    if node in done:
      return
    stack.append(node)
    for nxt in sorted(edges.get(node, ())):
      walk(nxt)
    stack.pop()
    done.add(node)

  for node in sorted(edges):
    walk(node)
  return found


def test_every_import_goes_to_the_same_or_a_lower_layer():
  assert not upward(GRAPH), "\n".join(upward(GRAPH))


def test_no_import_circle():
  assert not circles(GRAPH), "\n".join(circles(GRAPH))


def test_the_checks_catch_an_upward_import_and_a_circle(tmp_path):
  path = tmp_path / "m.py"
  path.write_text("import jax\nfrom mpvic_jax.jobs import explore\nif TYPE_CHECKING:\n"
                  "  from mpvic_jax import tasks\n\ndef f():\n"
                  "  from mpvic_jax.planning import cem\n")
  found = imports(path)
  assert found == {"mpvic_jax.jobs.explore", "mpvic_jax.planning.cem"}
  assert upward({"mpvic_jax.sim.env": found}) == [
      "mpvic_jax.sim.env (sim) imports mpvic_jax.jobs.explore (jobs)",
      "mpvic_jax.sim.env (sim) imports mpvic_jax.planning.cem (planning)"]
  assert circles({"mpvic_jax.a": {"mpvic_jax.b"}, "mpvic_jax.b": {"mpvic_jax.a"}})
  assert not circles({"mpvic_jax.tasks": {"mpvic_jax.tasks.env"}, "mpvic_jax.tasks.env": set()})


def test_no_module_over_the_size_limit():
  long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
  assert not long, long


def test_only_platform_asks_jax_for_its_backend():
  root = PACKAGE.parent
  askers = sorted(str(p.relative_to(root)) for folder in ("mpvic_jax", "benchmarks", "experiments",
                                                          "tests")
                  for p in (root / folder).rglob("*.py")
                  if "default_backend()" in p.read_text() and p.name != "test_layout.py")
  assert askers == ["mpvic_jax/platform.py"], askers
