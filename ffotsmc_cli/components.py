"""The registries of component types, and finding a class by the name a config gives it.

Plants (``plants/base.py``) and controllers (``control/base.py``) are components:
a built-in ``type`` maps to ``"module:Class"`` in its registry here, imported only
when used; any other name is an import path (``"mypkg.arm:MyArm"``) or the name of
an entry point of the component's group. Both resolve the same way in worker
processes and on remote workers, which re-import the class by the same name.

The registries live here, below every layer, so that the config models can
validate a component's table with the model its class declares (a plug-in's
``config_model``, a plant's ``check_config``) through :func:`component_class`,
without importing the layer the component belongs to.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from ffotsmc_cli import waits

#: Built-in plant types -> "module:Class".
PLANTS: dict[str, str] = {
    "siso": "ffotsmc_cli.plants.siso:SisoPlant",
    "pybullet": "ffotsmc_cli.plants.pybullet:PyBulletArm",
    "mujoco": "ffotsmc_cli.plants.mujoco:MuJoCoArm",
    "can": "ffotsmc_cli.plants.can.arm:CanArm",
}
#: Built-in controller types -> "module:Class".
CONTROLLERS: dict[str, str] = {
    "smc-spo": "ffotsmc_cli.control.controller:SlidingModeController",
    "pid": "ffotsmc_cli.control.pid:PIDController",
    "adrc": "ffotsmc_cli.control.adrc:ADRCController",
}
#: Per kind: (built-in registry, entry-point group, the base class every one subclasses).
KINDS: dict[str, tuple[dict[str, str], str, str]] = {
    "plant": (PLANTS, "ffotsmc.plants", "ffotsmc_cli.plants.base:Plant"),
    "controller": (CONTROLLERS, "ffotsmc.controllers", "ffotsmc_cli.control.base:Controller"),
}


def component_class(kind: str, type_name: str) -> type:
    """The class a ``kind`` ("plant", "controller") of ``type_name`` names; ValueError (one
    line) when it names none, cannot be imported, or is no subclass of the kind's base."""
    builtins, group, base_path = KINDS[kind]
    target = find_target(kind, type_name, builtins, group)
    obj = import_component(kind, type_name, target)
    base = import_component(kind, kind, base_path)
    if not (isinstance(obj, type) and issubclass(obj, base)):
        raise ValueError(
            f"{kind} type {type_name!r}: {target!r} is not a subclass of ffotsmc_cli {base.__name__}"
        )
    return obj


def find_target(kind: str, type_name: str, builtins: dict[str, str], group: str) -> str:
    """``"module:Class"`` for ``type_name``; ValueError (one line) when it names nothing."""
    target = builtins.get(type_name)
    if target is None and ":" not in type_name:
        for ep in entry_points(group=group, name=type_name):
            return ep.value
        raise ValueError(
            f"unknown {kind} type {type_name!r}: expected one of {', '.join(sorted(builtins))}, an "
            f"import path 'module:Class', or an entry point of the group {group!r}"
        )
    return target or type_name


#: Seconds a user's plant or controller module may take to import before the command gives
#: up (``waits.py``: ``$FFOTSMC_PLUGIN_IMPORT_TIMEOUT_S``).
PLUGIN_IMPORT_TIMEOUT_S = waits.PLUGIN_IMPORT_TIMEOUT_S


def import_component(kind: str, type_name: str, target: str) -> Any:
    """The object ``target`` (``"module:attr.attr"``) names; ValueError (one line) when it
    cannot be imported. A module not of this package (a user's) is imported with a
    bounded wait (:func:`_import_plugin`)."""
    module_name, _, attr = target.partition(":")
    if not all(part.isidentifier() for part in module_name.split(".")):
        # "./arm.py", "../pkg/arm", ".arm": a file path or a relative module, which
        # importlib cannot take (nor could a worker process find it by that name)
        raise ValueError(
            f"{kind} type {type_name!r}: {module_name[:80]!r} is not a module name; give a module "
            "importable from the Python path, 'mypkg.arm:MyArm' (PYTHONPATH=folder for a loose file)"
        )
    try:
        own = module_name == "ffotsmc_cli" or module_name.startswith("ffotsmc_cli.")
        obj: Any = (
            importlib.import_module(module_name) if own else _import_plugin(kind, type_name, module_name)
        )
        for part in attr.split("."):
            obj = getattr(obj, part)
    except ImportError as exc:
        raise ValueError(f"{kind} type {type_name!r}: cannot import {module_name!r} ({exc})") from None
    except AttributeError:
        raise ValueError(f"{kind} type {type_name!r}: {module_name!r} has no {attr!r}") from None
    return obj


def _import_plugin(kind: str, type_name: str, module_name: str) -> Any:
    """A user's module, imported on a thread of its own and waited for at most
    :data:`PLUGIN_IMPORT_TIMEOUT_S`: a module whose import never returns (a network
    wait, a lock, a loop) must not hang ``validate`` or ``run``. The thread is a
    daemon, left behind when the command gives up (it ends with the process)."""
    import sys
    import threading

    if module_name in sys.modules:
        return importlib.import_module(module_name)
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["module"] = importlib.import_module(module_name)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            result["error"] = exc

    th = threading.Thread(target=target, name=f"ffotsmc-import-{module_name}", daemon=True)
    th.start()
    th.join(PLUGIN_IMPORT_TIMEOUT_S)
    if th.is_alive():
        raise ValueError(
            f"{kind} type {type_name!r}: importing {module_name!r} did not finish within "
            f"{PLUGIN_IMPORT_TIMEOUT_S:g} s"
        )
    if "error" in result:
        exc = result["error"]
        if isinstance(exc, ImportError):
            raise exc
        raise ValueError(
            f"{kind} type {type_name!r}: importing {module_name!r} failed ({type(exc).__name__}: {exc})"
        ) from None
    return result["module"]
