"""The import graph of `orchestrator/` and `stereo/`, read from the source with `ast` (nothing is imported).

Rules (docs/ARCHITECTURE.md, "The map"):
- no circles, counting imports at module level and inside functions alike (an import inside a function that
  closes a circle only hides it);
- `stereo` never imports `orchestrator`, and inside `orchestrator` a room imports only the rooms below it
  (`ROOMS`);
- an import of a project module inside a function defers a heavy library: the module it names loads (at module
  level, itself or through what it imports) one of `HEAVY` that the importing module does not load already;
  a library imported inside a function is one of `HEAVY` (or optional: an extra), or says why in a comment.
  Exceptions: the command modules of `orchestrator.cli` (the parser is built from every one of them, so each
  command imports what it calls inside its function: `orchestrate --help` and shell completion load nothing
  else), and the few pairs in `ALLOWED`, each with its reason.

`python tests/test_import_graph.py` prints the counts of function-local imports and the longest modules.
"""
from __future__ import annotations

import ast
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("orchestrator", "stereo")

#: Libraries whose import costs a noticeable part of a second or more (or that are optional extras); numpy is one
#: on a busy machine (half a second), and the configuration and the command line's start go without it.
HEAVY = frozenset({"numpy", "torch", "cv2", "matplotlib", "pandas", "sqlalchemy", "alembic", "numba", "scipy", "timm",
                   "transformers", "huggingface_hub", "safetensors", "mlflow", "submitit", "tensorboard",
                   "pyarrow", "h5py", "psycopg", "onnx", "onnxruntime", "argcomplete"})

#: (importing module, imported module or "*"): why the import waits inside a function though it defers nothing heavy.
ALLOWED: dict[tuple[str, str], str] = {
    ("orchestrator.running.executors.forkserver", "*"):
        "the warm-up imports what jobs use in the warm process, whose forked children then become jobs",
    ("orchestrator.running.executors", "orchestrator.running.executors.local"):
        "`create_executor` loads the one back-end asked for; the package's interface (`base`) loads without them",
    ("orchestrator.running.executors", "orchestrator.running.executors.slurm"):
        "`create_executor` loads the one back-end asked for; the package's interface (`base`) loads without them",
    ("orchestrator.report", "orchestrator.report.render"):
        "`orchestrator.report.write_report` on first use: the report's data model loads without the renderers",
}

#: Imports against the rooms' order, each with its reason (importing module, imported module).
UPWARD: dict[tuple[str, str], str] = {
    ("orchestrator.config.executor", "orchestrator.running.executors.slurm_setup"):
        "the `executor.slurm` block is validated by the Slurm executor's own option table (plain data and checks)",
}

#: Packages whose function-local imports are not judged yet, with why (none once issue 18 has landed).
PENDING: dict[str, str] = {}

#: Rooms whose function-local imports of project modules are their design (see the module docstring).
LAZY_ROOMS = ("orchestrator.cli",)

#: The rooms, top to bottom (docs/ARCHITECTURE.md): a module imports only from its own room or the rooms below;
#: rooms sharing a line are independent of each other.
ROOMS = (("orchestrator.__main__",),
         ("orchestrator.cli",),
         ("orchestrator.report",),
         ("orchestrator.results",),
         ("orchestrator.running",),
         ("orchestrator.planning",),
         ("orchestrator.store", "orchestrator.demo"),
         ("orchestrator.config",),
         ("orchestrator.stats", "orchestrator.secrets"),
         ("stereo",))


@dataclass(frozen=True)
class Import:
    importer: str       # module name
    target: str         # a project module, or the top-level name of a library
    line: int
    local: bool         # inside a function
    project: bool
    commented: bool = False   # a comment on its line or the line above (its reason)


def module_files(root: Path = ROOT, packages=PACKAGES) -> dict[str, Path]:
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _project_module(name: str, modules) -> str | None:
    """The longest prefix of `name` that is a module of the project (None: not a project name)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def read_imports(modules: dict[str, Path], packages=PACKAGES) -> list[Import]:
    out = []
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        lines = path.read_text().splitlines()

        def commented(node) -> bool:
            above = lines[node.lineno - 2].strip() if node.lineno > 1 else ""
            return any("#" in line for line in lines[node.lineno - 1:node.end_lineno]) or above.startswith("#")

        def visit(node, local: bool) -> None:
            for child in ast.iter_child_nodes(node):
                inside = local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                if isinstance(child, ast.Import):
                    targets = [a.name for a in child.names]
                elif isinstance(child, ast.ImportFrom):
                    base = child.module or ""
                    if child.level:
                        here = name.split(".") if is_package else name.split(".")[:-1]
                        here = here[:len(here) - (child.level - 1)]
                        base = ".".join(here + ([base] if base else []))
                    # `from package import submodule` imports the submodule; `from module import name` the module
                    targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in child.names]
                else:
                    visit(child, inside)
                    continue
                for target in dict.fromkeys(targets):
                    project = target.split(".")[0] in packages
                    resolved = _project_module(target, modules) if project else target.split(".")[0]
                    if resolved and resolved != name:
                        out.append(Import(name, resolved, child.lineno, inside, project, commented(child)))
        with warnings.catch_warnings():   # a module's own invalid escapes are its tests' business
            warnings.simplefilter("ignore", SyntaxWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            tree = ast.parse(path.read_text(), str(path))
        visit(tree, False)
    return out


def find_cycles(imports: list[Import]) -> list[list[Import]]:
    """One circle per strongly connected component of the project graph, as the imports that close it."""
    edges: dict[str, dict[str, Import]] = {}
    for imp in imports:
        if imp.project:
            edges.setdefault(imp.importer, {}).setdefault(imp.target, imp)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def connect(v: str) -> None:   # Tarjan; the graph is small enough for recursion
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(component)

    for v in sorted(edges):
        if v not in index:
            connect(v)
    cycles = []
    for component in components:
        start = min(component)
        # breadth-first from `start` back to `start` inside the component: the shortest circle through it
        paths = {start: []}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w, imp in sorted(edges.get(v, {}).items()):
                    if w == start:
                        found = paths[v] + [imp]
                        break
                    if w in component and w not in paths:
                        paths[w] = paths[v] + [imp]
                        nxt.append(w)
                if found:
                    break
            frontier = nxt
        cycles.append(found)
    return cycles


def heavy_loads(imports: list[Import], modules) -> dict[str, frozenset[str]]:
    """For each module, the `HEAVY` libraries that importing it loads (module-level imports, transitively,
    with the packages above each module, which Python runs first)."""
    direct: dict[str, set[str]] = {m: set() for m in modules}
    for imp in imports:
        if not imp.local:
            direct[imp.importer].add(imp.target)
    for m in modules:   # importing a.b.c runs a/__init__ and a/b/__init__
        parent = m.rpartition(".")[0]
        if parent in modules:
            direct[m].add(parent)
    memo: dict[str, frozenset[str]] = {}

    def loads(m: str, seen: frozenset = frozenset()) -> frozenset[str]:
        if m in memo:
            return memo[m]
        out = set()
        for t in direct[m]:
            if t in modules:
                if t not in seen:
                    out |= loads(t, seen | {m})
            elif t in HEAVY:
                out.add(t)
        if not seen:
            memo[m] = frozenset(out)
        return frozenset(out)

    return {m: loads(m) for m in modules}


def local_import_faults(imports: list[Import], modules) -> list[str]:
    heavy = heavy_loads(imports, modules)
    faults = []
    for imp in imports:
        if not (imp.local and imp.project) or imp.importer.startswith(LAZY_ROOMS + tuple(PENDING)):
            continue
        if {(imp.importer, imp.target), (imp.importer, "*")} & set(ALLOWED) or heavy[imp.target] - heavy[imp.importer]:
            continue
        faults.append(f"{modules[imp.importer].relative_to(ROOT)}:{imp.line}: `{imp.target}` inside a function "
                      f"defers nothing heavy ({imp.importer} loads {sorted(heavy[imp.importer]) or 'nothing heavy'}, "
                      f"{imp.target} loads {sorted(heavy[imp.target]) or 'nothing heavy'}): import it at the top")
    return faults


def room_of(module: str) -> tuple[int, str] | None:
    for level, rooms in enumerate(ROOMS):
        for room in rooms:
            if module == room or module.startswith(room + "."):
                return level, room
    return None


def upward_imports(imports: list[Import], modules) -> list[str]:
    out = []
    for imp in imports:
        if not imp.project or imp.importer.startswith(tuple(PENDING)) or (imp.importer, imp.target) in UPWARD:
            continue
        here, there = room_of(imp.importer), room_of(imp.target)
        if here is None or there is None:
            out.append(f"{modules[imp.importer].relative_to(ROOT)}:{imp.line}: {imp.importer if here is None else imp.target}"
                       f" is in no room of ROOMS (add it where it belongs)")
        elif there[0] < here[0] or (there[0] == here[0] and there[1] != here[1] and there[1] != "stereo"):
            out.append(f"{modules[imp.importer].relative_to(ROOT)}:{imp.line}: {here[1]} imports {imp.target} "
                       f"({there[1]} is {'above it' if there[0] < here[0] else 'beside it'})")
    return out


def local_library_faults(imports: list[Import], modules) -> list[str]:
    return [f"{modules[i.importer].relative_to(ROOT)}:{i.line}: `{i.target}` inside a function is not heavy: import it "
            f"at the top, or say why in a comment" for i in imports
            if i.local and not i.project and i.target not in HEAVY and not i.commented
            and not i.importer.startswith(LAZY_ROOMS + tuple(PENDING))]


def describe(cycle: list[Import], modules) -> str:
    return " → ".join(f"{imp.importer} ({modules[imp.importer].relative_to(ROOT)}:{imp.line}"
                      f"{', in a function' if imp.local else ''})" for imp in cycle) + f" → {cycle[0].importer}"


# ------------------------------------------------------------------------------------------------ the tests

def test_the_reader_finds_a_circle_and_a_needless_local_import(tmp_path):
    """The checks themselves, on a hand-made package: a circle closed inside a function, and a light local import."""
    pkg = tmp_path / "orchestrator"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from orchestrator.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..a import x\n    import torch\n")
    (pkg / "c.py").write_text("import json\n\ndef g():\n    from orchestrator import a\n    from orchestrator import d\n")
    (pkg / "d.py").write_text("import torch\n")
    modules = module_files(tmp_path, ("orchestrator",))
    imports = read_imports(modules, ("orchestrator",))
    cycles = find_cycles(imports)
    assert [[(i.importer, i.target, i.local) for i in c] for c in cycles] == [
        [("orchestrator.a", "orchestrator.sub.b", False), ("orchestrator.sub.b", "orchestrator.a", True)]]
    heavy = heavy_loads(imports, modules)
    assert heavy["orchestrator.d"] == {"torch"} and heavy["orchestrator.sub.b"] == frozenset()
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        faults = local_import_faults(imports, modules)
    finally:
        ROOT = saved
    # b → a is light (a fault); c → a is light (a fault); c → d defers torch (allowed)
    assert [f.split(":")[0:2] for f in faults] == [[str(Path("orchestrator/c.py")), "4"],
                                                  [str(Path("orchestrator/sub/b.py")), "2"]]


def test_the_room_rule_refuses_an_import_from_above_or_beside():
    files = {m: ROOT / "orchestrator" / "x.py" for m in ("orchestrator.planning.plan", "orchestrator.store.schema")}
    def rule(importer, target):
        return upward_imports([Import(importer, target, 7, False, True)], files)
    assert "above it" in rule("orchestrator.planning.plan", "orchestrator.running.scheduler")[0]
    assert "beside it" in rule("orchestrator.store.schema", "orchestrator.demo.corpus")[0]
    assert rule("orchestrator.planning.plan", "orchestrator.config") == []
    assert rule("orchestrator.planning.plan", "stereo.models") == []


def test_no_circles():
    modules = module_files()
    cycles = find_cycles(read_imports(modules))
    assert not cycles, "import circles:\n" + "\n".join(describe(c, modules) for c in cycles)


def test_stereo_never_imports_orchestrator():
    modules = module_files()
    wrong = [f"{modules[i.importer].relative_to(ROOT)}:{i.line} imports {i.target}" for i in read_imports(modules)
             if i.importer.startswith("stereo") and i.target.split(".")[0] == "orchestrator"]
    assert not wrong, "\n".join(wrong)


def test_rooms_import_only_the_rooms_below():
    modules = module_files()
    wrong = upward_imports(read_imports(modules), modules)
    assert not wrong, "\n".join(wrong)


def test_function_local_imports_of_project_modules_defer_a_heavy_library():
    modules = module_files()
    imports = read_imports(modules)
    assert len(modules) > 100 and any(i.importer == "orchestrator.running.scheduler"
                                      and i.target == "orchestrator.store" for i in imports)
    faults = local_import_faults(imports, modules)
    assert not faults, "\n".join(faults)


def test_function_local_imports_of_libraries_are_heavy_or_give_their_reason():
    modules = module_files()
    faults = local_library_faults(read_imports(modules), modules)
    assert not faults, "\n".join(faults)


def counts(imports: list[Import]) -> dict[str, int]:
    """Function-local imports of project modules, one per import statement and project module it names."""
    local = [i for i in imports if i.local and i.project]
    own = [i for i in local if i.importer.startswith("orchestrator") and i.target.startswith("orchestrator")]
    return {"orchestrator's own modules, in orchestrator/": len(own),
            "... of which in orchestrator/cli/ (the commands' lazy imports)": sum(
                1 for i in own if i.importer.startswith(LAZY_ROOMS)),
            "project modules, in orchestrator/ and stereo/": len(local)}


if __name__ == "__main__":
    mods = module_files()
    for what, n in counts(read_imports(mods)).items():
        print(f"{n:5d}  function-local imports of {what}")
    print(f"{len(find_cycles(read_imports(mods))):5d}  circles")
    sizes = sorted((len(p.read_text().splitlines()), str(p.relative_to(ROOT))) for m, p in mods.items()
                   if m.startswith("orchestrator"))
    for n, p in sizes[-int(sys.argv[1]) if len(sys.argv) > 1 else -10:]:
        print(f"{n:5d}  {p}")
