"""The layer contracts in pyproject.toml cover the tree as it is: every base module of the core is listed as one that
may not import the rooms above it, every room is a layer, and every test folder is a layer of the code.

`make contracts` (part of `make test`) runs import-linter on these contracts; this test keeps the contracts from
going stale when a module or a room is added.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CORE = ROOT / "dragonfly_addon" / "core"


def contracts() -> dict[str, dict]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["importlinter"]
    return {contract["name"]: contract for contract in config["contracts"]}


def contract_of(kind: str, needle: str) -> dict:
    found = [c for name, c in contracts().items() if c["type"] == kind and needle in name]
    assert len(found) == 1, f"expected one {kind} contract about {needle!r}, found {len(found)}"
    return found[0]


def test_every_base_module_is_held_below_the_rooms():
    base = {f"dragonfly_addon.core.{p.stem}" for p in CORE.glob("*.py") if p.stem not in ("__init__", "__main__")}
    listed = set(contract_of("forbidden", "base")["source_modules"])
    assert listed == base, f"not listed: {sorted(base - listed)}; listed but gone: {sorted(listed - base)}"


def test_every_room_of_the_core_is_a_layer_and_is_forbidden_to_the_base():
    rooms = {p.name for p in CORE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    layers = contract_of("layers", "rooms")["layers"]
    in_layers = {name.strip() for layer in layers for name in layer.split(":")}
    assert in_layers == rooms
    forbidden = {m.rsplit(".", 1)[1] for m in contract_of("forbidden", "base")["forbidden_modules"]}
    assert forbidden == rooms


def test_the_extension_layers_name_every_part_of_the_package():
    package = ROOT / "dragonfly_addon"
    parts = {p.stem if p.is_file() else p.name for p in package.iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())}
    assert set(contract_of("layers", "extension")["layers"]) == parts


def test_test_folders_are_the_layers():
    folders = {p.name for p in (ROOT / "tests").iterdir() if p.is_dir() and not p.name.startswith((".", "__"))}
    assert folders == {"core", "formats", "offline", "editor", "runtime", "cli", "blender"}
    strays = [p.name for p in (ROOT / "tests").glob("test_*.py")]
    assert not strays, f"tests outside a layer folder: {strays}"


def test_test_modules_have_unique_names():
    """Test modules import each other by name (tests/conftest.py puts every folder on sys.path), so two test files of
    one name in two folders would shadow each other."""
    names: dict[str, list[str]] = {}
    for path in (ROOT / "tests").rglob("*.py"):
        if path.name != "conftest.py" and "fixtures" not in path.parts:
            names.setdefault(path.name, []).append(str(path.relative_to(ROOT)))
    assert not {n: p for n, p in names.items() if len(p) > 1}
