"""glTF 2.0 (``.glb``, ``.gltf``) without Blender: a reader and a writer of :class:`AnimatedModel` s.

Coordinates are the file's own: glTF is Y-up, right-handed, in metres, and the model comes back (and is written)
in those axes, untouched; the registry says ``up_axis="Y"`` and a program wanting Blender's Z-up applies
:data:`~dragonfly_addon.core.formats.Y_UP_TO_Z_UP`, as Blender's glTF importer does. ``container`` splits files
into JSON and buffers, ``accessors`` turns accessors into arrays, ``nodes`` holds the node tree, ``reader`` and
``writer`` map to and from the core model. Details and the parity figures against Blender are in ``docs/gltf.md``.
"""

from __future__ import annotations

import os
from pathlib import Path

from ...errors import DragonflyFormatError
from ...model import AnimatedModel
from .container import SUPPORTED_EXTENSIONS, parse
from .reader import GltfReport, GltfWarning, read_document


def load_gltf(path: str | os.PathLike) -> tuple[AnimatedModel, GltfReport]:
    """Read a ``.glb`` or ``.gltf`` file; returns the model and the report of what was skipped."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise DragonflyFormatError(f"{path}: cannot read: {error.strerror or error}") from None
    return load_gltf_bytes(data, source=str(path), folder=path.parent, name=path.stem)


def load_gltf_bytes(data: bytes, source: str = "<glTF bytes>", folder: str | os.PathLike | None = None,
                    name: str = "model") -> tuple[AnimatedModel, GltfReport]:
    """:func:`load_gltf` for bytes in memory (external buffers resolve against ``folder``)."""
    doc = parse(bytes(data), source, None if folder is None else Path(folder))
    return read_document(doc, name)


def read_gltf(path: str | os.PathLike) -> AnimatedModel:
    """The model of a ``.glb``/``.gltf`` file (skipped items are warned about as :class:`GltfWarning`)."""
    return load_gltf(path)[0]


def write_gltf(model: AnimatedModel, path: str | os.PathLike, *, cubic_tolerance: float | None = None) -> None:
    """Write ``model`` as ``.glb`` (binary) or ``.gltf`` (JSON with the buffer as a data URI), atomically;
    ``cubic_tolerance`` writes CUBICSPLINE channels as LINEAR keys within it (see :func:`.writer.write_gltf`)."""
    from .writer import write_gltf as write
    write(model, path, cubic_tolerance=cubic_tolerance)


__all__ = ["SUPPORTED_EXTENSIONS", "GltfReport", "GltfWarning", "load_gltf", "load_gltf_bytes", "read_gltf",
           "write_gltf"]
