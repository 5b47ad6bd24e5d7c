"""Workaround for Blender 5.0.1's bundled FBX importer failing on files that contain a light.

``io_scene_fbx/import_fbx.py`` (``blen_read_light``) does ``lamp.cycles.cast_shadow = lamp.use_shadow``, but
Cycles' ``CyclesLightSettings`` no longer has ``cast_shadow`` in 5.0, so the whole import stops with an
AttributeError. While :func:`fbx_light_workaround` is active the property group gets a throw-away
``cast_shadow`` BoolProperty, so that one assignment succeeds (the light keeps ``use_shadow``, which is what
Blender 5 actually renders with); the property is removed again on exit. Nothing else changes, and the patch is
skipped when the attribute exists (a fixed importer) or Cycles is absent.
"""

from __future__ import annotations

import contextlib


def _cycles_light_settings():
    try:
        from cycles.properties import CyclesLightSettings
    except ImportError:
        return None
    return CyclesLightSettings


def needs_workaround() -> bool:
    cls = _cycles_light_settings()
    return cls is not None and "cast_shadow" not in cls.bl_rna.properties


@contextlib.contextmanager
def fbx_light_workaround():
    """Context in which ``bpy.ops.import_scene.fbx`` can read files with lights on Blender 5.0.1."""
    import bpy

    cls = _cycles_light_settings()
    patched = cls is not None and "cast_shadow" not in cls.bl_rna.properties
    if patched:
        cls.cast_shadow = bpy.props.BoolProperty(name="Cast Shadow (Dragonfly FBX import workaround)")
    try:
        yield patched
    finally:
        if patched:
            del cls.cast_shadow
