"""Blender scene <-> core model, file formats, File > Import/Export entries."""
