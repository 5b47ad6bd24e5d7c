"""Core material <-> Blender material: diffuse colour, specular, roughness and one packed base-colour image."""

from __future__ import annotations

import numpy as np

from ..core import AnimatedModel, Material


def material_from_blender(material) -> Material:
    """A core Material from a Blender material (its Principled BSDF's base colour and image when it has one)."""
    if material is None:
        return Material(name="default")
    diffuse = tuple(material.diffuse_color)
    texture, image = "", None
    specular = (material.specular_intensity,) * 3
    power = (1.0 - material.roughness) * 128.0
    if material.node_tree is not None:
        for node in material.node_tree.nodes:
            if node.type == "BSDF_PRINCIPLED":
                color = node.inputs["Base Color"]
                if not color.is_linked:
                    diffuse = tuple(color.default_value)
                for link in color.links:
                    source = link.from_node
                    if source.type == "TEX_IMAGE" and source.image is not None:
                        texture = source.image.name
                        if source.image.packed_file is not None:
                            image = bytes(source.image.packed_file.data)
                break
    return Material(name=material.name, diffuse=diffuse, specular=specular, specular_power=power,
                    texture=texture, image=image)


def build_materials(model: AnimatedModel) -> list:
    """New Blender materials for ``model.materials``, in order (a packed image node when the material has one)."""
    import bpy

    out = []
    for material in model.materials:
        blender = bpy.data.materials.new(material.name)
        blender.diffuse_color = material.diffuse
        blender.specular_intensity = float(np.mean(material.specular))
        blender.roughness = float(np.clip(1.0 - material.specular_power / 128.0, 0.0, 1.0))
        if blender.node_tree is None:  # Blender < 5 creates materials without nodes
            blender.use_nodes = True
        bsdf = next((n for n in blender.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = material.diffuse
            if material.image:
                image = bpy.data.images.new(material.texture or material.name, 1, 1)
                image.pack(data=material.image, data_len=len(material.image))
                image.source = "FILE"
                node = blender.node_tree.nodes.new("ShaderNodeTexImage")
                node.image = image
                blender.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
        out.append(blender)
    return out
