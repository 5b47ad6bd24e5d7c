"""The Blender extension as a user gets it: built by Blender's own tool, installed into a fresh user repository,
registered, used for one import/edit/export, then disabled and uninstalled without leaving anything behind."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")


ROOT = Path(__file__).resolve().parents[2]
MANIFEST = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
REPO = "user_default"
PACKAGE = f"bl_ext.{REPO}.{MANIFEST['id']}"  # what Blender names the installed extension

# Operator ids the scripting contract fixes (issue 5); the rest of the expected registrations are derived from
# the package's own `classes` tuples, so that adding a class without registering it fails here.
FIXED_OPERATORS = {
    "dragonfly.edit_begin", "dragonfly.pick_bone", "dragonfly.rotate_bone", "dragonfly.scale_bone",
    "dragonfly.translate_bone", "dragonfly.reset_bone", "dragonfly.add_keyframe", "dragonfly.delete_keyframe",
    "dragonfly.create_take", "dragonfly.delete_take", "dragonfly.play", "dragonfly.apply", "dragonfly.edit_end",
}
FILE_MENUS = ("TOPBAR_MT_file_import", "TOPBAR_MT_file_export")
UI_BASES = ("Operator", "Panel", "Menu", "UIList", "PropertyGroup", "AddonPreferences", "Header", "Gizmo",
            "GizmoGroup", "KeyingSetInfo")


def blender_ext_tool() -> Path:
    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    assert tool.is_file(), f"Blender's extension tool is missing: {tool}"
    return tool


def run_tool(*args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, str(blender_ext_tool()), *args], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, f"blender_ext {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory) -> Path:
    """The zip `make extension` built (`make test` passes it in DRAGONFLY_EXTENSION_ZIP), or one built here the
    same way (same tool, same source directory); validated either way."""
    given = os.environ.get("DRAGONFLY_EXTENSION_ZIP")
    if given:
        out = Path(given)
        assert out.name == f"{MANIFEST['id']}-{MANIFEST['version']}.zip" and out.is_file(), out
    else:
        out = tmp_path_factory.mktemp("dist") / f"{MANIFEST['id']}-{MANIFEST['version']}.zip"
        run_tool("build", "--source-dir", str(ROOT), "--output-filepath", str(out))
    run_tool("validate", str(out))
    return out


def test_manifest_fields():
    assert MANIFEST["schema_version"] == "1.0.0"
    assert MANIFEST["type"] == "add-on"
    assert len(MANIFEST["tagline"]) <= 64 and not MANIFEST["tagline"].endswith(".")
    assert tuple(map(int, MANIFEST["version"].split("."))) >= (0, 1, 0)
    assert MANIFEST["blender_version_min"] == "4.2.0"
    assert all(lic.startswith("SPDX:") for lic in MANIFEST["license"])
    assert MANIFEST["permissions"]["files"]
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert pyproject["project"]["version"] == MANIFEST["version"], "pyproject and manifest versions differ"


def test_zip_holds_the_addon_and_nothing_else(extension_zip):
    names = set(zipfile.ZipFile(extension_zip).namelist())
    assert {"blender_manifest.toml", "__init__.py", "dragonfly_addon/__init__.py"} <= names
    sources = {p.relative_to(ROOT).as_posix() for p in (ROOT / "dragonfly_addon").rglob("*.py")
               if "__pycache__" not in p.parts}
    assert sources <= names, f"sources missing from the zip: {sorted(sources - names)}"
    for excluded in ("tests/", "benchmarks/", "scripts/", "docs/", ".venv", ".git", "out/", "dist/"):
        assert not any(n.startswith(excluded) for n in names), f"{excluded} leaked into the zip"
    assert not any(n.endswith(".pyc") or "__pycache__" in n for n in names)


def _package_modules() -> list:
    return [m for name, m in sorted(sys.modules.items()) if m is not None and name.startswith(PACKAGE + ".")]


def _declared_classes() -> list[type]:
    """Every class a module of the installed package lists in its `classes` tuple (the registration contract)."""
    seen: dict[int, type] = {}
    for module in _package_modules():
        for cls in getattr(module, "classes", ()) or ():
            seen[id(cls)] = cls
    return list(seen.values())


def _registered_package_classes() -> list[type]:
    """Every class Blender has registered whose code lives in the installed package."""
    found = []
    for base_name in UI_BASES:
        stack = list(getattr(bpy.types, base_name).__subclasses__())
        while stack:
            cls = stack.pop()
            stack.extend(cls.__subclasses__())
            if cls.__module__.startswith(PACKAGE) and getattr(cls, "is_registered", False):
                found.append(cls)
    return found


def _menu_entries() -> dict[str, list]:
    entries = {}
    for menu_name in FILE_MENUS:
        menu = getattr(bpy.types, menu_name)
        menu._dyn_ui_initialize()
        entries[menu_name] = [f for f in menu.draw._draw_funcs if getattr(f, "__module__", "").startswith(PACKAGE)]
    return entries


def _handlers() -> list:
    found = []
    for name in dir(bpy.app.handlers):
        handlers = getattr(bpy.app.handlers, name)
        if isinstance(handlers, list):
            found += [(name, h) for h in handlers if getattr(h, "__module__", "").startswith(PACKAGE)]
    return found


def _operator_exists(idname: str) -> bool:
    module, _, name = idname.partition(".")
    try:
        getattr(getattr(bpy.ops, module), name).get_rna_type()
    except (AttributeError, KeyError):
        return False
    return True


def _file_operator(classes, direction: str, extension: str) -> str:
    for cls in classes:
        if issubclass(cls, bpy.types.Operator) and getattr(cls, "filename_ext", None) == extension \
                and direction in cls.bl_idname.split(".")[-1]:
            return cls.bl_idname
    raise AssertionError(f"the extension registers no {direction} operator for {extension}")


def _two_bone_model(core):
    """A skinned two-bone arm with one take, built with the *installed* copy's core."""
    skeleton = core.Skeleton(names=["upper", "lower"], parents=[-1, 0],
                             rest_translations=[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    # A box along +Y from 0 to 2, the lower half bound to "lower".
    xs, ys, zs = np.meshgrid([-0.1, 0.1], [0.0, 0.5, 1.0, 1.5, 2.0], [-0.1, 0.1], indexing="ij")
    positions = np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1)
    grid = np.arange(positions.shape[0]).reshape(2, 5, 2)
    quads = []
    for j in range(4):  # the four long sides
        quads += [(grid[0, j, 0], grid[1, j, 0], grid[1, j + 1, 0], grid[0, j + 1, 0]),
                  (grid[0, j, 1], grid[0, j + 1, 1], grid[1, j + 1, 1], grid[1, j, 1]),
                  (grid[0, j, 0], grid[0, j + 1, 0], grid[0, j + 1, 1], grid[0, j, 1]),
                  (grid[1, j, 0], grid[1, j, 1], grid[1, j + 1, 1], grid[1, j + 1, 0])]
    quads += [(grid[0, 0, 0], grid[0, 0, 1], grid[1, 0, 1], grid[1, 0, 0]),
              (grid[0, 4, 0], grid[1, 4, 0], grid[1, 4, 1], grid[0, 4, 1])]
    triangles = np.array([(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads])
    joints = np.zeros((len(positions), 4), dtype=np.int32)
    joints[:, 0] = (positions[:, 1] > 1.0).astype(np.int32)
    weights = np.zeros((len(positions), 4))
    weights[:, 0] = 1.0
    geometry = core.Geometry(positions=positions, indices=triangles, joints=joints, weights=weights)
    bend = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, np.sin(np.pi / 8), np.cos(np.pi / 8)],
                     [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])
    take = core.Take("bend", [core.Track("lower", rotation=core.Channel(np.array([0.0, 0.5, 1.0]), bend))])
    return core.AnimatedModel(skeleton=skeleton, geometry=geometry, materials=[core.Material("skin")],
                              takes=[take], name="arm")


def _quat_x(angle: float) -> np.ndarray:
    return np.array([np.sin(angle / 2), 0.0, 0.0, np.cos(angle / 2)])


def _user_repository():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    repo = next(r for r in bpy.context.preferences.extensions.repos if r.module == REPO)
    # Re-enabling the repository makes Blender re-map the `bl_ext.<repo>` package to the (new) directory.
    repo.enabled = False
    repo.enabled = True
    assert sys.modules[f"bl_ext.{REPO}"].__path__ == [repo.directory]
    return repo


@pytest.fixture
def fresh_user_repository(tmp_path, monkeypatch):
    """Blender's user resources (and so the `user_default` extension repository) in an empty temp folder."""
    monkeypatch.setenv("BLENDER_USER_RESOURCES", str(tmp_path / "user"))
    repo = _user_repository()
    assert Path(repo.directory).is_relative_to(tmp_path), f"user repository is not fresh: {repo.directory}"
    yield repo
    monkeypatch.undo()
    _user_repository()


def test_install_register_use_uninstall(extension_zip, fresh_user_repository, tmp_path):
    repo = fresh_user_repository
    assert not _registered_package_classes() and not _handlers()

    result = bpy.ops.extensions.package_install_files(filepath=str(extension_zip), repo=REPO,
                                                      enable_on_install=True)
    installed_dir = Path(repo.directory) / MANIFEST["id"]
    try:
        assert result == {"FINISHED"}
        assert installed_dir.is_dir()
        assert PACKAGE in bpy.context.preferences.addons, "the extension did not enable"
        installed = sys.modules[PACKAGE]
        assert Path(installed.__file__).resolve().is_relative_to(installed_dir.resolve())

        # Every class the package declares is registered, and nothing registered is undeclared.
        declared = _declared_classes()
        assert declared, "the installed package declares no classes"
        assert all(cls.is_registered for cls in declared), \
            f"declared but not registered: {[c.__name__ for c in declared if not c.is_registered]}"
        undeclared = {c.__name__ for c in _registered_package_classes()} - {c.__name__ for c in declared}
        assert not undeclared, f"registered outside a `classes` tuple: {sorted(undeclared)}"

        operator_ids = {cls.bl_idname for cls in declared if issubclass(cls, bpy.types.Operator)}
        assert FIXED_OPERATORS <= operator_ids, f"missing operators: {sorted(FIXED_OPERATORS - operator_ids)}"
        assert all(_operator_exists(i) for i in operator_ids)
        panels = [cls for cls in declared if issubclass(cls, bpy.types.Panel)]
        assert any(p.bl_space_type == "VIEW_3D" and p.bl_region_type == "UI" and p.bl_category == "Dragonfly"
                   for p in panels), "no View3D > Sidebar > Dragonfly panel"
        assert all(hasattr(bpy.types, p.__name__) for p in panels)
        menus = _menu_entries()
        assert all(menus.values()), f"missing File menu entries: {[m for m, f in menus.items() if not f]}"

        # One import / edit / export through the installed copy (its own core, its own operators).
        core = importlib.import_module(PACKAGE + ".dragonfly_addon.core")
        dfly = importlib.import_module(PACKAGE + ".dragonfly_addon.core.formats.dfly")
        source = tmp_path / "arm.dfly"
        dfly.save(_two_bone_model(core), source)
        import_id = _file_operator(declared, "import", ".dfly")
        export_id = _file_operator(declared, "export", ".dfly")
        module, name = import_id.split(".")
        assert getattr(getattr(bpy.ops, module), name)(filepath=str(source)) == {"FINISHED"}
        armature = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
        bpy.context.view_layer.objects.active = armature
        armature.select_set(True)
        assert bpy.ops.dragonfly.edit_begin() == {"FINISHED"}
        assert bpy.ops.dragonfly.rotate_bone(take="bend", time=0.5, bone="lower", rotation=(0.5, 0.0, 0.0),
                                             relative=False) == {"FINISHED"}
        assert bpy.ops.dragonfly.apply() == {"FINISHED"}
        target = tmp_path / "arm_edited.dfly"
        module, name = export_id.split(".")
        assert getattr(getattr(bpy.ops, module), name)(filepath=str(target)) == {"FINISHED"}
        assert bpy.ops.dragonfly.edit_end() == {"FINISHED"}

        original, edited = dfly.load(source), dfly.load(target)
        lower = original.skeleton.names.index("lower")
        before = core.sample(original.take("bend"), original.skeleton, 0.5).rotations[lower]
        after = core.sample(edited.take("bend"), edited.skeleton, 0.5).rotations[lower]
        transforms = importlib.import_module(PACKAGE + ".dragonfly_addon.core.transforms")
        expected = transforms.quat_multiply(before, _quat_x(0.5))
        assert abs(abs(float(np.dot(after, expected))) - 1.0) < 1e-5, (before, after, expected)
        untouched = core.sample(edited.take("bend"), edited.skeleton, 1.0).rotations[lower]
        assert abs(abs(float(np.dot(untouched, original.take("bend").track("lower").rotation.values[2]))) - 1) < 1e-5
    finally:
        if PACKAGE in bpy.context.preferences.addons:
            bpy.ops.preferences.addon_disable(module=PACKAGE)
        assert PACKAGE not in bpy.context.preferences.addons
        # Nothing of the package may stay registered once disabled.
        leftovers = [c.__name__ for c in _registered_package_classes()]
        assert not leftovers, f"still registered after disable: {leftovers}"
        assert not _handlers(), f"handlers left after disable: {_handlers()}"
        assert not any(_menu_entries().values()), f"menu entries left after disable: {_menu_entries()}"
        result = bpy.ops.extensions.package_uninstall(repo_directory=repo.directory, pkg_id=MANIFEST["id"])
        assert result == {"FINISHED"}
        assert not installed_dir.exists()
        bpy.ops.wm.read_factory_settings(use_empty=True)

