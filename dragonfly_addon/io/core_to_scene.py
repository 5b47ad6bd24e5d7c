"""Core model -> Blender scene: the names callers use, re-exported from the entity modules that implement them
(:mod:`.model`, :mod:`.animation`, :mod:`.armature`)."""

from .animation import SLERP_TOLERANCE, armature_action_slot, mark_action, take_to_action
from .armature import pose_armature
from .model import model_to_scene

__all__ = ["SLERP_TOLERANCE", "mark_action", "model_to_scene", "pose_armature", "take_to_action"]


def _slot_for(action, armature_obj):
    """Deprecated (``operators.editor_state`` until the editor store replaces it): :func:`.animation.armature_action_slot`
    with ``ensure=True``."""
    return armature_action_slot(armature_obj, action, ensure=True)


def _channelbag_for(action, slot):
    """Deprecated (``operators.editor_state`` until the editor store replaces it): ``slot``'s channel bag, created
    when missing, by the rule of :func:`.animation.armature_channelbag`."""
    from bpy_extras.anim_utils import action_ensure_channelbag_for_slot, action_get_channelbag_for_slot

    return action_get_channelbag_for_slot(action, slot) or action_ensure_channelbag_for_slot(action, slot)
