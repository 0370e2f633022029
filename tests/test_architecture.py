"""The shape of the code: derived docs match the registry, no import cycles, small modules."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from v360 import docs
from v360.product import default_registry

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "v360"


@pytest.mark.parametrize("rel, begin, end, func", docs.TABLES)
def test_generated_doc_tables_are_the_registry(rel, begin, end, func):
    text = (ROOT / rel).read_text(encoding="utf-8")
    assert docs.table_in(text, begin, end) == getattr(docs, func)(default_registry()), \
        f"{rel} is out of date: run python -m v360.docs"


def test_array_table_lists_every_output_with_its_stage():
    reg = default_registry()
    rows = docs.array_table(reg).splitlines()[2:]
    got = {r.split(" | ")[0].lstrip("| "): r.rsplit(" | ", 1)[1].rstrip(" |") for r in rows}
    assert got == reg.array_owner and len(rows) == len(reg.array_owner)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """v360 modules imported anywhere in the file (module level and inside functions: a cycle
    through a lazy import is still a cycle of the design), relative imports resolved."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            # a package's own __init__ runs before any of its modules: not an edge of the design
            if t and t != name and not name.startswith(t + "."):
                out.add(t)
    return out


def import_graph() -> dict[str, set[str]]:
    files = sorted(PACKAGE.rglob("*.py"))
    modules = {_module_name(p) for p in files}
    return {_module_name(p): _imports(p, modules) for p in files}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of the graph (as a path a -> ... -> a), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles_in_v360():
    graph = import_graph()
    assert "v360.pipeline.state.state" in graph and graph["v360.pipeline.plan.plan"] >= {"v360.pipeline.state.state"}
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


# --------------------------------------------------------------------------------------------
# Package layers: the framework below the product
# --------------------------------------------------------------------------------------------
# v360's packages (pipeline's sub-packages each count as one), lowest first. A package imports only
# packages of lower layers (peers in one layer import none of each other). The stage framework is at
# the ground floor; the product (which stages exist, and what they are) sits above the framework,
# and the composition root (v360/product.py) above the stages; the reader, docs and export use the
# product's registry, so they are above it.
LAYERS = [
    ["v360.errors", "v360.conventions", "v360.splits"],  # the contract, in code
    ["v360.fileio"],  # user files, atomic replace, temp names
    ["v360.framework"],  # Stage, Params, ArraySpec, Registry, TaskContext; subprocess lifecycle
    ["v360.labels"],  # label tables
    ["v360.sources"],  # building adapters (the framework's input formats: no stage)
    ["v360.pipeline.io"],  # the store's bytes: file API, shard codec, temps of killed runs
    ["v360.pipeline.state"],  # task state: keys, the marker, evaluate, input fingerprints
    ["v360.pipeline.ownership"],  # whose location or folder it is (store, report, export)
    ["v360.pipeline.store"],  # the store: arrays, metadata, marker cache, lock, --verify
    ["v360.pipeline.plan"],  # building lists, config, the plan
    ["v360.pipeline.run"],  # executing tasks: schedule, dask and inline loops
    ["v360.pipeline.cli"],  # v360-build / v360-stage, --status / --dry-run text
    ["v360.stages"],  # the product's label/layout stages
    ["v360.layout"],  # wall corners from boundaries (pure)
    ["v360.sample_geometry"],  # one sample's geometry from its arrays
    ["v360.render"],  # the render stage (Blender)
    ["v360.report"],  # the QA report stage
    ["v360.product"],  # the composition root: the product's registry
    ["v360.reader"],  # the dataset users' API
    ["v360.docs", "v360.export"],  # generated docs; v360-export
]
FRAMEWORK = {"v360.framework"} | {u for layer in LAYERS for u in layer if u.startswith("v360.pipeline.")}
PRODUCT = {"v360.stages", "v360.layout", "v360.sample_geometry", "v360.render", "v360.report", "v360.product",
           "v360.reader", "v360.docs", "v360.export"}
GROUND = {"v360.framework": {"v360.errors", "v360.conventions"}}  # the stage framework imports only these


def package_of(module: str) -> str | None:
    """The layer unit of a module: v360.<package> (v360.pipeline.<sub-package> inside pipeline);
    None for the namespace packages v360 and v360.pipeline, which hold no code."""
    parts = module.split(".")
    if parts[:2] == ["v360", "pipeline"]:
        return ".".join(parts[:3]) if len(parts) > 2 else None
    return ".".join(parts[:2]) if len(parts) > 1 else None


def layer_violations(graph: dict[str, set[str]], layers: list[list[str]]) -> list[str]:
    """Each import of `graph` (module -> modules) from a package to one of its own layer or above."""
    rank = {u: i for i, layer in enumerate(layers) for u in layer}
    bad = []
    for mod, targets in sorted(graph.items()):
        src = package_of(mod)
        for t in sorted(targets):
            dst = package_of(t)
            if src is None or dst is None or dst == src:
                continue
            if src not in rank or dst not in rank:
                bad.append(f"{mod} -> {t}: package {src if src not in rank else dst} is in no layer")
            elif rank[dst] >= rank[src]:
                bad.append(f"{mod} -> {t}: {src} may import only packages below it")
    return bad


def test_layer_checker_finds_an_upward_import():
    graph = {"v360.a.x": {"v360.b.y"}, "v360.b.y": set(), "v360.c": {"v360.a.x"}}
    assert layer_violations(graph, [["v360.a"], ["v360.b"], ["v360.c"]]) == [
        "v360.a.x -> v360.b.y: v360.a may import only packages below it"]
    assert layer_violations(graph, [["v360.b"], ["v360.a"], ["v360.c"]]) == []
    assert layer_violations(graph, [["v360.b", "v360.a"], ["v360.c"]]) != []  # peers import none of each other
    assert layer_violations({"v360.pipeline.p.m": {"v360.pipeline.q"}}, [["v360.pipeline.q"]]) != []  # unlisted


def test_no_package_imports_one_above_it():
    graph = import_graph()
    listed = {u for layer in LAYERS for u in layer}
    found = {package_of(m) for m in graph} - {None}
    assert found == listed, f"packages not in LAYERS: {sorted(found - listed)}; gone: {sorted(listed - found)}"
    bad = layer_violations(graph, LAYERS)
    assert bad == [], "imports against the layer order:\n" + "\n".join(bad)


def test_the_framework_imports_no_product_package():
    graph = import_graph()
    bad = sorted(f"{m} -> {t}" for m, ts in graph.items() if package_of(m) in FRAMEWORK
                 for t in ts if package_of(t) in PRODUCT)
    assert bad == [], "the framework imports the product:\n" + "\n".join(bad)
    for unit, allowed in GROUND.items():
        out = sorted(f"{m} -> {t}" for m, ts in graph.items() if package_of(m) == unit
                     for t in ts if package_of(t) not in allowed | {unit, None})
        assert out == [], f"{unit} imports more than {sorted(allowed)}:\n" + "\n".join(out)


def test_no_framework_module_names_a_stage():
    """What pipeline needs of a stage is a hook on Stage (preflight, describe_plan, describe_store,
    scope): no module of the framework compares with, or looks up, a product stage's name."""
    names = set(default_registry().names)
    bad = []
    for p in sorted(PACKAGE.rglob("*.py")):
        if package_of(_module_name(p)) not in FRAMEWORK:
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Constant) and node.value in names:
                bad.append(f"{p.relative_to(ROOT)} line {node.lineno}: {node.value!r}")
    assert bad == [], "\n".join(bad)


# Modules another branch is splitting (remove the entry when it lands).
SIZE_EXCEPTIONS: dict[str, str] = {}  # path -> why it may stay over the limit (none today)


@pytest.mark.parametrize("path", sorted(str(p.relative_to(ROOT)) for p in PACKAGE.rglob("*.py")))
def test_no_module_over_500_lines(path):
    if path in SIZE_EXCEPTIONS:
        pytest.skip(SIZE_EXCEPTIONS[path])
    n = len((ROOT / path).read_text(encoding="utf-8").splitlines())
    assert n <= 520, f"{path}: {n} lines (keep modules under ~500 lines)"


# --------------------------------------------------------------------------------------------
# Size budget: no function over 60 lines in v360/
# --------------------------------------------------------------------------------------------
FUNCTION_LINES = 60

# The functions over the budget today (issue 27), each to be split when its module is next worked on;
# remove an entry when it is (a stale entry fails the test too).
FUNCTION_SIZE_EXCEPTIONS = {
    "v360/render/scene.py::BlenderScene._build_mesh",  # bpy mesh, materials and Cryptomatte ids in one pass
    "v360/render/scene.py::BlenderScene._calibrate_centre_offset",  # the panorama-centre calibration render
    "v360/render/shard.py::render_views",  # a shard's render loop (views x cameras, server protocol)
    "v360/sources/common.py::transfer_face_labels",  # label transfer onto a fused mesh
    "v360/sources/obj.py::read_obj",  # the OBJ reader's one pass over the lines
    "v360/sources/ply.py::_parse_header",  # the PLY header grammar
    "v360/sources/synthetic/real_rooms.py::build_real_room",  # one generator of scan-like rooms
    "v360/sources/synthetic/writers.py::_write_house",  # the .house writer, record by record
    "v360/stages/crf.py::fill_layout",  # the CRF stage's pure function (stages/ are being reworked)
    "v360/stages/floor_checks.py::column_floor_boundary",  # the per-column floor boundary checks
    # over the budget after wave 4's branches met in one merge (each grew on a branch that had no budget yet)
    "v360/stages/bottom_boundary.py::view_bottom_boundary",  # seen and reconstructed floor edges per view
    "v360/stages/edge_scan.py::_continues",  # the depth-continuity test of a filled pixel, per surface
}


def function_sizes(source: str) -> dict[str, int]:
    """{qualified name (Class.method, outer.inner): lines from `def` to its last line} of every
    function in `source`."""
    out: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = prefix + child.name
                if not isinstance(child, ast.ClassDef):
                    out[name] = child.end_lineno - child.lineno + 1
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


def test_function_sizes_counts_methods_and_nested_functions():
    src = "class A:\n    def f(self):\n        def g():\n            pass\n        return g\n\n\ndef h():\n    pass\n"
    assert function_sizes(src) == {"A.f": 4, "A.f.g": 2, "h": 2}


def test_no_function_over_60_lines_in_v360():
    found = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        for name, n in function_sizes(p.read_text(encoding="utf-8")).items():
            if n > FUNCTION_LINES:
                found[f"{p.relative_to(ROOT).as_posix()}::{name}"] = n
    over = {k: n for k, n in found.items() if k not in FUNCTION_SIZE_EXCEPTIONS}
    assert over == {}, f"functions over {FUNCTION_LINES} lines (split them): {over}"
    stale = sorted(FUNCTION_SIZE_EXCEPTIONS - set(found))
    assert stale == [], f"no longer over {FUNCTION_LINES} lines: remove from FUNCTION_SIZE_EXCEPTIONS: {stale}"


def test_pyproject_lists_every_package():
    """A package missing from [tool.setuptools] packages is left out of a non-editable install."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in PACKAGE.rglob("__init__.py")}
    assert found - listed == set(), f"packages missing from pyproject.toml: {sorted(found - listed)}"


# --------------------------------------------------------------------------------------------
# Module contracts: a name that starts with "_" is private to its module
# --------------------------------------------------------------------------------------------
def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_crossings(source: str, name: str, package: str, modules: set[str]) -> list[str]:
    """`from m import _y` and `m._y` in `source` (module `name`, in `package`) where m is
    another v360 module: a private name used across a module boundary."""
    tree = ast.parse(source)
    aliases: dict[str, str] = {}  # local name -> the v360 module it is bound to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in modules:
                    aliases[a.asname or a.name.partition(".")[0]] = a.name if a.asname else a.name.partition(".")[0]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod not in modules or mod == name:
                continue
            for a in node.names:
                if f"{mod}.{a.name}" in modules:
                    aliases[a.asname or a.name] = f"{mod}.{a.name}"
                elif _private(a.name):
                    found.append(f"line {node.lineno}: from {mod} import {a.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            # m._y or pkg.m._y, where m is a v360 module other than this one
            parts, v = [], node.value
            while isinstance(v, ast.Attribute):
                parts.append(v.attr)
                v = v.value
            if isinstance(v, ast.Name) and v.id in aliases:
                mod = ".".join([aliases[v.id]] + parts[::-1])
                if mod in modules and mod != name:
                    found.append(f"line {node.lineno}: {mod}.{node.attr}")
    return found


def _modules() -> set[str]:
    return {_module_name(p) for p in PACKAGE.rglob("*.py")}


def test_private_crossing_finder_finds_them():
    mods = {"v360", "v360.a", "v360.b"}
    src = ("from v360.b import _x, y\nfrom . import b\nimport v360.b\nimport v360.b as bb\n"
           "b._z\nv360.b._w\nbb._q\nself._ok\nb.__doc__\n")
    got = private_crossings(src, "v360.a", "v360", mods)
    assert got == ["line 1: from v360.b import _x", "line 5: v360.b._z", "line 6: v360.b._w", "line 7: v360.b._q"]
    assert private_crossings("from .a import _x\n", "v360.a", "v360", mods) == []  # its own name


def test_no_private_names_cross_modules_in_v360():
    modules = _modules()
    bad = []
    for p in sorted(PACKAGE.rglob("*.py")):
        name = _module_name(p)
        package = name if p.name == "__init__.py" else name.rpartition(".")[0]
        bad += [f"{p.relative_to(ROOT)} {b}" for b in private_crossings(p.read_text(encoding="utf-8"), name,
                                                                         package, modules)]
    assert bad == [], "private names used across modules (make them public or keep them inside):\n" + "\n".join(bad)


# bench/ measures internals on purpose; each use of a private v360 name is listed with its reason.
BENCH_PRIVATE_ALLOWED = {
    # the driver bench times the dask path of the runner without the CLI around it
    ("bench/driver.py", "v360.pipeline.run.runner._run_dask"),
}


def test_bench_uses_only_listed_private_names():
    modules = _modules()
    bad = []
    for p in sorted((ROOT / "bench").rglob("*.py")):
        for b in private_crossings(p.read_text(encoding="utf-8"), "bench", "bench", modules):
            if (str(p.relative_to(ROOT)), b.split(": ", 1)[1]) not in BENCH_PRIVATE_ALLOWED:
                bad.append(f"{p.relative_to(ROOT)} {b}")
    assert bad == [], "\n".join(bad)


# --------------------------------------------------------------------------------------------
# One error root: every exception class v360 defines is a V360Error
# --------------------------------------------------------------------------------------------
# Not user-facing errors (each with its reason); every other exception class defined in v360/ must
# derive from v360.errors.V360Error, so the CLI's one handler reports it with its exit status.
ERROR_ROOT_EXCEPTIONS = {
    "v360.pipeline.cli.build._Terminated",  # SIGTERM unwinding the run (a BaseException, like KeyboardInterrupt)
}


def exception_classes() -> dict[str, type]:
    """Every exception class defined in a v360 module (importing a module never starts Blender)."""
    import importlib

    out = {}
    for name in sorted(_modules()):
        mod = importlib.import_module(name)
        for obj in vars(mod).values():
            if isinstance(obj, type) and issubclass(obj, BaseException) and obj.__module__ == name:
                out[f"{name}.{obj.__qualname__}"] = obj
    return out


def test_every_v360_error_derives_from_the_root():
    from v360.errors import V360Error

    found = exception_classes()
    assert {"v360.errors.ExportError", "v360.errors.CornerError", "v360.pipeline.cli.build._Terminated"} <= set(found)
    bad = sorted(n for n, c in found.items() if not issubclass(c, V360Error) and n not in ERROR_ROOT_EXCEPTIONS)
    assert bad == [], f"exception classes outside the V360Error root: {bad}"
