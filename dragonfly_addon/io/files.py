"""Import and export by file extension. glTF/GLB, FBX and BVH go through Blender's own bundled add-ons (the bridge
then works on whatever they create); every other extension is the core's one registry,
:data:`dragonfly_addon.core.formats.FORMATS`: read into an AnimatedModel and built with the bridge, or converted
with :func:`.model.armature_to_model` and written. Two of those get more in Blender: ``.x`` its axis conversion
(:mod:`.directx_x`), ``.dfly`` export its ``compress=`` option. :func:`register_format` adds or replaces a handler.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path

from ..core.errors import DragonflyError
from ..core.formats import FORMATS
from .fbx_workaround import fbx_light_workaround

_DATA_KINDS = ("objects", "armatures", "meshes", "materials", "actions", "images", "lights", "cameras")

#: extension -> importer(context, path) -> armature object
IMPORTERS: dict[str, Callable] = {}
#: extension -> exporter(context, armature_obj, path) -> None
EXPORTERS: dict[str, Callable] = {}


def register_format(extension: str, importer: Callable | None = None, exporter: Callable | None = None) -> None:
    """Add (or replace) the importer/exporter of ``extension`` (with the dot, e.g. ``".x"``)."""
    extension = extension.lower()
    if importer is not None:
        IMPORTERS[extension] = importer
    if exporter is not None:
        EXPORTERS[extension] = exporter


def model_importer(read: Callable) -> Callable:
    """An importer from a bpy-free reader ``read(path) -> AnimatedModel``: builds it with the bridge."""
    def importer(context, path):
        from .model import model_to_scene
        return model_to_scene(context, read(path), name=Path(path).stem)
    return importer


def _core_importer(extension: str) -> Callable:
    """The importer of a core format: its reader as registered when the file is read."""
    return model_importer(lambda path: FORMATS[extension].read(Path(path)))


def _core_exporter(extension: str) -> Callable:
    def exporter(context, armature_obj, path):
        from .model import armature_to_model

        model, _ = armature_to_model(armature_obj, context=context)
        FORMATS[extension].write(model, Path(path))
    return exporter


def _add_core_formats() -> None:
    """Handlers for the core's formats that have none yet (formats the core registers later are added on use)."""
    for extension, entry in FORMATS.items():
        if entry.read is not None:
            IMPORTERS.setdefault(extension, _core_importer(extension))
        if entry.write is not None:
            EXPORTERS.setdefault(extension, _core_exporter(extension))


def _extension(path) -> str:
    return Path(path).suffix.lower()


def _handler(table: dict, path: str, verb: str):
    """The importer or exporter registered in ``table`` for ``path``'s extension; refuses unknown extensions."""
    _add_core_formats()
    extension = _extension(path)
    handler = table.get(extension)
    if handler is None:
        raise DragonflyError(f"{path}: cannot {verb} {extension or 'files without an extension'} "
                             f"(known: {', '.join(sorted(table))})")
    return handler


def import_file(context, path) -> object:
    """Import ``path`` by its extension and return the armature object it created.

    Raises DragonflyError for unknown extensions, missing files, or files with no armature; on failure the
    datablocks the importer created are removed, so the .blend is not left half-changed.
    """
    path = os.fspath(path)
    importer = _handler(IMPORTERS, path, "import")
    if not Path(path).is_file():
        raise DragonflyError(f"{path}: no such file")
    import bpy

    before = {kind: set(getattr(bpy.data, kind)) for kind in _DATA_KINDS}
    try:
        return importer(context, path)
    except Exception:
        _remove_new(before)
        raise


def export_file(context, armature_obj, path, **options):
    """Export ``armature_obj`` (with the meshes it deforms and its actions) to ``path`` by extension.

    ``options`` go to the format's exporter: ``.dfly`` takes ``compress=`` (a tolerance as a fraction of the
    skeleton's height, see ``core.compress``) and ``effort=``, and returns the compression reports; other formats
    take none.
    """
    path = os.fspath(path)
    exporter = _handler(EXPORTERS, path, "export")
    if armature_obj is None or armature_obj.type != "ARMATURE":
        raise DragonflyError(f"{path}: export needs an armature object, got "
                             f"{'nothing' if armature_obj is None else repr(armature_obj.name)}")
    if options and exporter is not _export_dfly:
        raise DragonflyError(f"{path}: export options {', '.join(sorted(options))} are only for .dfly files")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return exporter(context, armature_obj, path, **options)


def _remove_new(before: dict) -> None:
    import bpy

    for kind, old in before.items():
        data = getattr(bpy.data, kind)
        for block in [b for b in data if b not in old]:
            with contextlib.suppress(ReferenceError, RuntimeError):
                data.remove(block)


# --- Blender's own importers and exporters ---------------------------------------------------------------------

def _new_armature(before_objects: set, path: str):
    import bpy

    created = [o for o in bpy.data.objects if o not in before_objects]
    armatures = [o for o in created if o.type == "ARMATURE"]
    if not armatures:
        raise DragonflyError(f"{path}: the file has no armature (objects: "
                             f"{', '.join(o.name for o in created) or 'none'})")
    # the one with the most bones when a file holds several
    return max(armatures, key=lambda o: len(o.data.bones))


def _check(result, what: str, path: str) -> None:
    if "FINISHED" not in result:
        raise DragonflyError(f"{path}: Blender's {what} importer/exporter did not finish ({', '.join(result)})")


def _via_operator(operator_name: str, **kwargs) -> Callable:
    def importer(context, path):
        import bpy

        before = set(bpy.data.objects)
        category, name = operator_name.split(".")
        operator = getattr(getattr(bpy.ops, category), name)
        if operator_name == "import_scene.fbx":
            with fbx_light_workaround():
                result = operator(filepath=path, **kwargs)
        else:
            result = operator(filepath=path, **kwargs)
        _check(result, operator_name, path)
        return _new_armature(before, path)
    return importer


@contextlib.contextmanager
def _selected(context, armature_obj):
    """Select the armature and the meshes it deforms (restoring selection and the active object afterwards)."""
    from .mesh import deformed_meshes

    view_layer = context.view_layer
    previous_selection = [o for o in context.scene.objects if o.select_get()]
    previous_active = view_layer.objects.active
    try:
        for obj in previous_selection:
            obj.select_set(False)
        for obj in [armature_obj] + deformed_meshes(armature_obj, context.scene):
            obj.select_set(True)
        view_layer.objects.active = armature_obj
        yield
    finally:
        for obj in context.scene.objects:
            obj.select_set(obj in previous_selection)
        view_layer.objects.active = previous_active


def _export_gltf(context, armature_obj, path):
    import bpy

    export_format = "GLB" if path.lower().endswith(".glb") else "GLTF_SEPARATE"
    with _selected(context, armature_obj):
        result = bpy.ops.export_scene.gltf(filepath=path, export_format=export_format, use_selection=True,
                                           export_animations=True, export_skins=True)
    _check(result, "glTF", path)


def _export_fbx(context, armature_obj, path):
    import bpy

    with _selected(context, armature_obj):
        result = bpy.ops.export_scene.fbx(filepath=path, use_selection=True, object_types={"ARMATURE", "MESH"},
                                          add_leaf_bones=False, bake_anim=True)
    _check(result, "FBX", path)


def _export_bvh(context, armature_obj, path):
    import bpy

    anim = armature_obj.animation_data
    start, end = context.scene.frame_start, context.scene.frame_end
    if anim is not None and anim.action is not None:
        first, last = anim.action.frame_range
        start, end = int(first), round(last)
    with _selected(context, armature_obj):
        result = bpy.ops.export_anim.bvh(filepath=path, frame_start=start, frame_end=max(end, start + 1))
    _check(result, "BVH", path)


# --- core formats with more to do in Blender -------------------------------------------------------------------

def _export_dfly(context, armature_obj, path, compress: float | None = None, effort: str = "best"):
    """The model as .dfly; ``compress``: every take compressed within that fraction of the skeleton's height."""
    from ..core.offline.models import compress_model
    from .model import armature_to_model

    model, _ = armature_to_model(armature_obj, context=context)
    reports = []
    if compress is not None:
        model, reports = compress_model(model, compress, relative=True, effort=effort)
    from .editor_store import attach_layers
    attach_layers(armature_obj, model.takes)  # an edited armature's layers go into the file with its takes
    FORMATS[".dfly"].write(model, Path(path))
    return reports


def _import_dfly(context, path):
    """The model of a .dfly file; a file whose takes carry editor layers opens in the editor with them."""
    from .model import model_to_scene

    model = FORMATS[".dfly"].read(Path(path))
    armature = model_to_scene(context, model, name=Path(path).stem)
    layered = {take.name: take.layers for take in model.takes if getattr(take, "layers", None) is not None}
    if layered:
        from .editor_store import begin
        begin(context, armature, layers=layered)
    return armature


def _import_x(context, path):
    from .directx_x import import_x
    return import_x(context, path)


def _export_x(context, armature_obj, path):
    from .directx_x import export_x
    export_x(context, path, armature_obj)


_add_core_formats()
register_format(".dfly", _import_dfly, _export_dfly)
register_format(".x", _import_x, _export_x)
register_format(".glb", _via_operator("import_scene.gltf"), _export_gltf)
register_format(".gltf", _via_operator("import_scene.gltf"), _export_gltf)
register_format(".fbx", _via_operator("import_scene.fbx"), _export_fbx)
register_format(".bvh", _via_operator("import_anim.bvh"), _export_bvh)
