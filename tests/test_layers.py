"""The package's layers (docs/design.md section 2): no module imports one of a
higher layer, read from the source (its AST, as test_lint reads it with ruff),
lazy imports inside functions included. ``import si_mitsuba`` itself, the
entry point that picks the variant and registers the plugins, is allowed
anywhere."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Low to high; a module may import its own layer and those below. A package
# stands for every module in it; a module not listed has the layer of the
# nearest package above it that is.
LAYERS = [
    ["si_mitsuba.errors", "si_mitsuba.checks", "si_mitsuba.files", "si_mitsuba._environment"],
    ["si_mitsuba.generators"],
    ["si_mitsuba.scalar"],
    [
        "si_mitsuba.transport.lines",
        "si_mitsuba.transport.delta",
        "si_mitsuba.transport.environment",
        "si_mitsuba.transport.textures",
        "si_mitsuba.transport.live",
    ],
    ["si_mitsuba.transport.media"],
    ["si_mitsuba.transport.atlas"],
    ["si_mitsuba.transport.operators", "si_mitsuba.transport.iteration"],
    ["si_mitsuba.transport.display"],
    ["si_mitsuba.transport.gradients"],
    ["si_mitsuba.transport.settings"],
    ["si_mitsuba.transport.solve", "si_mitsuba.transport"],
    ["si_mitsuba.plugins"],
    ["si_mitsuba.study"],
    ["si_mitsuba"],
]
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


def layer(module: str) -> int | None:
    parts = module.split(".")
    for k in range(len(parts), 0, -1):
        rank = RANK.get(".".join(parts[:k]))
        if rank is not None:
            return rank
    return None


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "plugins":  # installed as si_mitsuba.plugins
        parts = ["si_mitsuba", "plugins", *parts[1:]]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports(path: Path, module: str):
    """``(line, imported module)`` of every import in the file."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for alias in node.names:  # from p import m: the module p.m where there is one
                sub = f"{target}.{alias.name}"
                yield node.lineno, sub if is_module(sub) else target


def is_module(name: str) -> bool:
    parts = name.split(".")
    if parts[:2] == ["si_mitsuba", "plugins"]:
        parts = ["plugins", *parts[2:]]
    path = ROOT.joinpath(*parts)
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def sources():
    for top in ("si_mitsuba", "plugins"):
        yield from sorted((ROOT / top).rglob("*.py"))


def test_no_module_imports_a_higher_layer():
    upward = []
    for path in sources():
        module = module_name(path)
        own = layer(module)
        assert own is not None, f"{module} has no layer: add it to LAYERS"
        for line, target in imports(path, module):
            # The root package itself (the variant, the plugins registered) may be imported anywhere.
            theirs = layer(target) if target.startswith("si_mitsuba.") else None
            # A package's __init__ may gather what is below it (its map); nothing else imports up.
            gathers = path.name == "__init__.py" and target.startswith(module)
            if theirs is not None and theirs > own and not gathers:
                where = f"{path.relative_to(ROOT)}:{line} ({module}, layer {own})"
                upward.append(f"{where} imports {target} (layer {theirs})")
    assert not upward, "imports up the layers:\n" + "\n".join(upward)


def test_every_transport_subpackage_has_a_map():
    for init in sorted((ROOT / "si_mitsuba" / "transport").glob("*/__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc.splitlines()) >= 3, f"{init.relative_to(ROOT)}: its docstring is the package's map"
        for module in sorted(p.stem for p in init.parent.glob("*.py") if p.name != "__init__.py"):
            named = f"{module}.py" in doc or f"``{module}``" in doc
            assert named, f"{init.relative_to(ROOT)}'s map does not name {module}"
