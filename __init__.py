"""Blender extension entry point (the repository top is the extension's source, beside blender_manifest.toml).

Blender installs the zip as the package ``bl_ext.<repo>.dragonfly``; the add-on itself is its subpackage
``dragonfly_addon``, which only uses relative imports, so it works under any package name. Outside Blender,
import ``dragonfly_addon`` (or ``dragonfly_addon.core``) directly; this file is not part of the pip package.
"""

# pytest imports this file when it collects the repository as a package, possibly as a top-level module
# (no parent package) when the checkout's folder name is not an identifier: then there is nothing to re-export.
if __package__:
    from .dragonfly_addon import register, unregister

    __all__ = ["register", "unregister"]
