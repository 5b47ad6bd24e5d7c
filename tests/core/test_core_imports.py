"""The core is Blender-free: every core module (formats included) imports with bpy and mathutils unimportable,
``import dragonfly_addon`` does not import bpy, and ``pip install .`` in a fresh venv gives the core."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import venv
from pathlib import Path

import pytest

import dragonfly_addon

PACKAGE_PARENT = Path(dragonfly_addon.__file__).resolve().parents[1]
REPO = Path(__file__).resolve().parents[2]

BLOCKER = textwrap.dedent("""
    import importlib.abc, sys
    BLOCKED = ("bpy", "mathutils", "bmesh", "gpu", "bgl", "blf", "aud", "freestyle", "imbuf", "idprop")
    attempts = []

    class NoBlender(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                attempts.append(name)
                raise ImportError(f"{name} is blocked: the core must not need Blender")
            return None

    sys.meta_path.insert(0, NoBlender())
    for name in list(sys.modules):
        if name.split(".")[0] in BLOCKED:
            del sys.modules[name]
""")


def run_python(code: str, **kwargs) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PACKAGE_PARENT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, env=env,
                          timeout=300, **kwargs)


def test_every_core_and_formats_module_imports_without_blender():
    code = BLOCKER + textwrap.dedent("""
        import importlib, importlib.util, pkgutil
        import dragonfly_addon.core
        names = []
        for package in (dragonfly_addon.core,):
            names.append(package.__name__)
            for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
                names.append(info.name)
        for name in names:
            if name.endswith("__main__"):
                continue
            if name.endswith("._kernels_numba") and importlib.util.find_spec("numba") is None:
                continue  # the optional compiled kernels (dragonfly-animation[fast])
            importlib.import_module(name)
        assert not attempts, f"tried to import {attempts}"
        assert not any(m.split(".")[0] in BLOCKED for m in sys.modules), "a Blender module got imported"
        print(len(names), "modules:", " ".join(names))
    """)
    result = run_python(code)
    assert result.returncode == 0, result.stderr + result.stdout
    imported = result.stdout.split("modules:")[1].split()
    for required in ("dragonfly_addon.core.sampling", "dragonfly_addon.core.skinning", "dragonfly_addon.core.pose",
                     "dragonfly_addon.core.blending", "dragonfly_addon.core.bounds", "dragonfly_addon.core.formats",
                     "dragonfly_addon.core.formats.bvh", "dragonfly_addon.core.offline", "dragonfly_addon.core.editor",
                     "dragonfly_addon.core.runtime", "dragonfly_addon.core.cli"):
        assert required in imported


def test_core_public_api_is_exported():
    from dragonfly_addon import core

    for name in ("Skeleton", "Channel", "Track", "Take", "Interpolation", "LoopMode", "Geometry", "Material",
                 "AnimatedModel", "LocalPose", "sample", "blend", "to_root", "final_poses", "bind_pose", "skin",
                 "bounding_sphere", "DragonflyError"):
        assert name in core.__all__ and hasattr(core, name)


def test_importing_the_addon_package_does_not_import_bpy():
    code = textwrap.dedent("""
        import sys
        import dragonfly_addon
        import dragonfly_addon.core
        assert "bpy" not in sys.modules, "import dragonfly_addon pulled in bpy"
        assert "mathutils" not in sys.modules
        assert callable(dragonfly_addon.register) and callable(dragonfly_addon.unregister)
        print("ok")
    """)
    result = run_python(code)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


def test_the_core_runs_with_blender_blocked():
    code = BLOCKER + textwrap.dedent("""
        import numpy as np
        from dragonfly_addon.core import Channel, Geometry, Skeleton, Take, Track, final_poses, sample, skin, to_root
        skeleton = Skeleton(["a", "b"], np.array([-1, 0]), rest_translations=np.array([[0, 0, 0], [1.0, 0, 0]]))
        take = Take("t", [Track("b", rotation=Channel(np.array([0.0, 1.0]), np.array([[0, 0, 0, 1.0], [0, 0, 1, 0]])))])
        palette = final_poses(to_root(sample(take, skeleton, 1.0), skeleton), skeleton)
        geometry = Geometry(np.array([[2.0, 0, 0]]), np.zeros((0, 3), int), joints=np.array([[1, 0, 0, 0]]),
                            weights=np.array([[1.0, 0, 0, 0]]))
        print(skin(palette, geometry)[0].round(9).tolist())
    """)
    result = run_python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[[0.0, 0.0, 0.0]]"


@pytest.mark.slow
def test_pip_install_into_a_fresh_venv_gives_an_importable_core(tmp_path):
    if not (REPO / "pyproject.toml").is_file():
        pytest.skip("not running from a source checkout")
    source = tmp_path / "src"
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE", "blender_manifest.toml"):
        if (REPO / name).is_file():
            shutil.copy2(REPO / name, source / name)
    shutil.copytree(REPO / "dragonfly_addon", source / "dragonfly_addon",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(env_dir)
    python = env_dir / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    install = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                              str(source)], check=False, capture_output=True, text=True, env=env, timeout=900)
    if install.returncode != 0 and "No matching distribution" in install.stderr:
        pytest.skip(f"no package index reachable for numpy/setuptools: {install.stderr[-300:]}")
    assert install.returncode == 0, install.stderr
    check = subprocess.run([str(python), "-c", textwrap.dedent("""
        import sys
        import dragonfly_addon.core as core
        assert "site-packages" in core.__file__, core.__file__
        assert "bpy" not in sys.modules
        try:
            import bpy  # noqa: F401
        except ImportError:
            print("no bpy")
        print(core.Skeleton(["a"], [-1]).bone_count)
    """)], check=False, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert check.returncode == 0, check.stderr
    assert check.stdout.split() == ["no", "bpy", "1"]
