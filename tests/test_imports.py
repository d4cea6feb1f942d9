"""The package's import structure: no cycles between modules, light leaves, layers kept.

The graph counts every ``import`` of a neuralsurf module wherever it is written: at the top,
inside functions, and under ``if TYPE_CHECKING:`` (a cycle hidden there is still a design
loop, only postponed to run time).
"""

import ast
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "neuralsurf"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The neuralsurf modules that module ``name`` (file ``path``) imports, anywhere in it.

    ``from a.b import c`` counts as importing ``a.b.c`` when that is a module, else ``a.b``
    (the package's ``__init__``, itself an edge: it imports modules too).
    """
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
            targets = [t for t in targets if t in known] or [base]
            if len(targets) > 1:
                targets = targets[:-1]  # the submodules named, not their package too
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imported(name, path, known) for name, path in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_find_cycle_sees_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_graph_counts_type_checking_and_function_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from neuralsurf.data.scene import Scene\n"
        "def f():\n    import neuralsurf.mesh.io\n    from neuralsurf.data import load\n"
    )
    known = {"neuralsurf.data", "neuralsurf.data.scene", "neuralsurf.data.load", "neuralsurf.mesh"}
    known.add("neuralsurf.mesh.io")
    got = imported("neuralsurf.x", src, known)
    assert got == {"neuralsurf.data.scene", "neuralsurf.mesh.io", "neuralsurf.data.load"}


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_commands_are_not_imported_below_them():
    """``commands/`` parse arguments and print: nothing else imports them, nor one another
    (shared argparse helpers live in ``commands/options.py``)."""
    graph = import_graph()
    shared = {"neuralsurf.commands", "neuralsurf.commands.options"}
    bad = [
        f"{a} imports {b}"
        for a, deps in graph.items()
        for b in deps
        if b.startswith("neuralsurf.commands.")
        and b not in shared
        and a not in ("neuralsurf.cli", "neuralsurf.__main__")
    ]
    assert not bad, bad


def imports_after(code: str) -> set[str]:
    """The neuralsurf and torch modules loaded by ``code`` in a fresh interpreter."""
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return {m for m in out if m.startswith(("neuralsurf", "torch"))}


def test_capture_module_is_a_light_leaf():
    """Every loader imports ``Capture`` and ``Normalization``; the module holding them needs
    neither torch nor any neuralsurf module besides ``errors``."""
    loaded = imports_after("from neuralsurf.data.capture import Capture, Normalization")
    assert loaded == {
        "neuralsurf",
        "neuralsurf.data",
        "neuralsurf.data.capture",
        "neuralsurf.errors",
    }


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        node = todo.pop()
        if node not in seen:
            seen.add(node)
            todo.extend(graph.get(node, ()))
    return seen


def test_a_finished_run_is_opened_without_the_trainer():
    """``render``, ``mesh``, ``eval`` and ``view`` open a run folder (``neuralsurf.run``: the
    settings, the checkpoint, the model at its last step) without reaching ``train/``: the
    training loop is one job, opening its result another."""
    graph = import_graph()
    for start in (
        "neuralsurf.run",
        "neuralsurf.commands.render",
        "neuralsurf.commands.mesh",
        "neuralsurf.commands.eval",
    ):
        bad = sorted(m for m in reachable(graph, start) if m.startswith("neuralsurf.train"))
        assert not bad, f"{start} reaches {bad}"
    loaded = imports_after("import neuralsurf.commands.render")
    assert not [m for m in loaded if m.startswith("neuralsurf.train")]
    assert "neuralsurf.run" in loaded


def test_test_modules_do_not_import_each_other():
    """What several test files share lives in ``builders.py`` and ``tiny.py``, not in a test
    module another one imports (which would run its tests twice and tie the two together)."""
    folder = Path(__file__).parent
    tests = {p.stem for p in folder.glob("test_*.py")}
    bad = []
    for path in sorted(folder.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            else:
                continue
            bad += [f"{path.name} imports {n}" for n in names if n in tests]
    assert not bad, bad
