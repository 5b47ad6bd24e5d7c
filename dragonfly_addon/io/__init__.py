"""The Blender side: Blender scene <-> core model, and files by extension; no operators or UI (those are in
``operators``/``panels``). Importing this package never imports bpy.

``model`` composes the entity bridges ``armature`` (skeleton <-> armature), ``mesh`` (geometry <-> meshes,
weights), ``material``, ``animation`` (take -> action; the one action-slot / channel-bag rule) and
``animation_reader`` (action -> take), over ``curves`` (F-curves as numpy), ``blender_math`` and ``report``.
``files`` dispatches import/export by extension
(Blender's glTF, FBX and BVH add-ons, else the core's format registry; ``directx_x`` turns ``.x`` Y-up to Z-up;
``fbx_workaround`` patches Blender 5.0.1's FBX importer). ``editor_store`` keeps the editor's adapter in the .blend.
"""

from .files import EXPORTERS, IMPORTERS, export_file, import_file, model_importer, register_format

__all__ = ["EXPORTERS", "IMPORTERS", "export_file", "import_file", "model_importer", "register_format"]
