"""Formats room: bpy-free readers and writers of model files, and the one registry of them by extension.

``dfly`` (Dragonfly's binary model), ``bvh`` (mocap, read only) and ``directx_x`` (the thesis's DirectX .x) turn
files into :class:`~dragonfly_addon.core.model.AnimatedModel` s and back. The registry below is what the
``dragonfly`` command, batch conversion and the Blender File menus consult; a program adds a format with
:func:`register_format`. Inside Blender, formats Blender itself reads (glTF, FBX, BVH) go through Blender's own
importers instead (``dragonfly_addon.io.files``); every other extension is read with the reader registered here.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import DragonflyFormatError
from ..model import AnimatedModel


@dataclass(frozen=True)
class FileFormat:
    """One file format: ``read(path) -> AnimatedModel`` and ``write(model, path)`` (either may be None)."""

    extension: str  #: lower case, with the dot: ".dfly"
    label: str  #: for messages and menus: "Dragonfly (.dfly)"
    read: Callable[[Path], AnimatedModel] | None = None
    write: Callable[[AnimatedModel, Path], None] | None = None
    #: the file's up axis as its reader gives it: "Y" (DirectX .x, BVH) or "Z" (.dfly holds Blender's axes); a
    #: program moving models between formats turns Y-up to Z-up with :data:`Y_UP_TO_Z_UP`, as Blender's importers do
    up_axis: str = "Z"
    #: keyword options the writer takes beyond (model, path), e.g. ("cubic_tolerance",) for glTF
    write_options: tuple[str, ...] = ()


#: extension (lower case, with the dot) -> its :class:`FileFormat`
FORMATS: dict[str, FileFormat] = {}


def _normal_extension(extension: str) -> str:
    extension = extension.lower()
    return extension if extension.startswith(".") else "." + extension


#: +90 degrees about X: a Y-up model (DirectX .x, BVH) in Blender's Z-up axes, as Blender's importers turn them with
#: their default -Z forward, Y up; its transpose turns back
Y_UP_TO_Z_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))


def register_format(extension: str, label: str, read: Callable | None = None, write: Callable | None = None,
                    up_axis: str = "Z", write_options: tuple[str, ...] = ()) -> FileFormat:
    """Add (or replace) the reader and writer of files ending in ``extension``; returns the registered format.
    ``write_options`` names the keyword options ``write`` accepts (see :func:`write_model`)."""
    if up_axis not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    entry = FileFormat(_normal_extension(extension), label, read, write, up_axis, tuple(write_options))
    FORMATS[entry.extension] = entry
    return entry


def format_of(path: str | os.PathLike, need: str = "read") -> FileFormat:
    """The registered format of ``path`` (by extension) that can ``need`` ("read" or "write"); refuses others,
    naming the extensions that can."""
    suffix = Path(path).suffix.lower()
    entry = FORMATS.get(suffix)
    if entry is None or getattr(entry, need) is None:
        known = ", ".join(sorted(e for e, f in FORMATS.items() if getattr(f, need) is not None))
        raise DragonflyFormatError(f"{os.fspath(path)}: cannot {need} {suffix or 'files without an extension'!r} "
                                   f"files without Blender; known: {known}")
    return entry


def read_model(path: str | os.PathLike) -> AnimatedModel:
    """Read any file the registry knows (by extension) into an AnimatedModel."""
    return format_of(path, "read").read(Path(path))


def write_model(model: AnimatedModel, path: str | os.PathLike, **options) -> None:
    """Write ``model`` to ``path`` in the format its extension names (atomically: the writers use a temporary
    file and a rename). ``options`` go to the format's writer; an option it does not take is refused by name,
    e.g. ``cubic_tolerance`` (glTF only: CUBICSPLINE channels as LINEAR keys within it, for Blender's importer)."""
    entry = format_of(path, "write")
    unknown = sorted(set(options) - set(entry.write_options))
    if unknown:
        takes = f"takes {', '.join(entry.write_options)}" if entry.write_options else "takes no options"
        raise ValueError(f"the {entry.label} writer does not take {', '.join(unknown)} ({takes})")
    entry.write(model, Path(path), **options)


def _read_dfly(path: Path) -> AnimatedModel:
    from .dfly import load
    return load(path)


def _write_dfly(model: AnimatedModel, path: Path) -> None:
    from .dfly import save
    save(model, path)


def _read_bvh(path: Path) -> AnimatedModel:
    from .bvh import read_bvh
    return read_bvh(path)


def _read_x(path: Path) -> AnimatedModel:
    from .directx_x import read_x
    return read_x(path)


def _write_x(model: AnimatedModel, path: Path) -> None:
    from .directx_x import write_x
    write_x(model, path)


def _read_gltf(path: Path) -> AnimatedModel:
    from .gltf import read_gltf
    return read_gltf(path)


def _write_gltf(model: AnimatedModel, path: Path, cubic_tolerance: float | None = None) -> None:
    from .gltf import write_gltf
    write_gltf(model, path, cubic_tolerance=cubic_tolerance)


register_format(".dfly", "Dragonfly (.dfly)", _read_dfly, _write_dfly)
register_format(".bvh", "BVH (.bvh)", _read_bvh, up_axis="Y")
register_format(".x", "DirectX (.x)", _read_x, _write_x, up_axis="Y")
# glTF 2.0 is Y-up, metres; the reader and writer keep the file's axes (see formats/gltf)
register_format(".glb", "glTF binary (.glb)", _read_gltf, _write_gltf, up_axis="Y", write_options=("cubic_tolerance",))
register_format(".gltf", "glTF (.gltf)", _read_gltf, _write_gltf, up_axis="Y", write_options=("cubic_tolerance",))

__all__ = ["FORMATS", "Y_UP_TO_Z_UP", "FileFormat", "format_of", "read_model", "register_format", "write_model"]
