"""File format readers and writers that need no bpy (BVH, DirectX .x)."""
