"""Blender operators: read context -> call core/adapter -> write Blender data -> report."""
