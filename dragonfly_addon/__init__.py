"""Dragonfly: key-frame skeletal animation editor for Blender, over a numpy core (``dragonfly_addon.core``).

Importing this package never imports bpy; Blender calls :func:`register` / :func:`unregister`, which do.
"""

# Module names registered in order (and unregistered in reverse); each has register()/unregister().
_MODULE_NAMES: tuple[str, ...] = ("properties", "operators.runtime_bridge", "operators.editor", "operators.files",
                                  "operators.retarget", "panels.main", "panels.retarget")
_registered: list = []


def register() -> None:
    import importlib

    for name in _MODULE_NAMES:
        module = importlib.import_module(f".{name}", __package__)
        module.register()
        _registered.append(module)


def unregister() -> None:
    while _registered:
        _registered.pop().unregister()
