"""Blender scene -> core model: the names callers use, re-exported from the entity modules that implement them
(:mod:`.model`, :mod:`.armature`, :mod:`.mesh`, :mod:`.animation_reader`, :mod:`.animation`, :mod:`.report`)."""

from .animation import armature_action_slot as action_slot_for
from .animation_reader import action_to_take, armature_actions
from .armature import find_armature, skeleton_from_armature
from .mesh import deformed_meshes, geometry_from_meshes, split_corners
from .model import armature_to_model
from .report import ConversionReport

__all__ = ["ConversionReport", "action_slot_for", "action_to_take", "armature_actions", "armature_to_model",
           "deformed_meshes", "find_armature", "geometry_from_meshes", "skeleton_from_armature", "split_corners"]
