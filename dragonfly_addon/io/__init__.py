"""Blender scene <-> core model, file formats, File > Import/Export entries.

``scene_to_core`` / ``core_to_scene`` are the bridge; ``files`` dispatches import/export by extension;
``operators`` adds File > Import/Export "Dragonfly (.dfly)". Importing this package never imports bpy.
"""

from .files import EXPORTERS, IMPORTERS, export_file, import_file, model_importer, register_format

__all__ = ["EXPORTERS", "IMPORTERS", "export_file", "import_file", "model_importer", "register_format"]
