"""hairgi's codeless applied API schemas: ``HairGIPointsAPI`` and ``HairGIMeshAPI``.

The schemas (``schemas/schema.usda``, generated into ``plugin/hairgi/resources``)
say what the output layer's properties mean: type, units, space, interpolation.
They add no behaviour and no C++: a USD process knows them once it has
registered the plugin, either through :func:`register` (``import hairgi`` does
it) or through the environment, for tools that never import hairgi::

    PXR_PLUGINPATH_NAME=$(python -c "import hairgi.schema as s; print(s.plugin_path())") usdview out.usdc

Applying a schema only writes its name into the prim's ``apiSchemas``
(``prim.AddAppliedSchema``), which needs no registry: an output written by a
process that could not register the plugin in time (see :func:`register`) is
the same file.

This module imports ``pxr``: it is USD code, like ``usd_io``.
"""

from __future__ import annotations

import os
import warnings

from pxr import Plug, Usd

POINTS_API = "HairGIPointsAPI"
MESH_API = "HairGIMeshAPI"
PLUGIN_NAME = "hairgi"

_PLUGIN_ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "plugin")

_registered = False
_warned = False


def plugin_path() -> str:
    """The folder holding the plugin's ``plugInfo.json``, for ``PXR_PLUGINPATH_NAME``."""
    return os.path.join(_PLUGIN_ROOT, PLUGIN_NAME, "resources")


def register() -> None:
    """Registers the schema plugin with USD; safe to call any number of times.

    It does not build USD's schema registry (that would shut out schema
    plugins registered after ``import hairgi``). USD builds that registry
    once, the first time anything asks for a prim definition (opening a stage
    does); a plugin registered later is known to ``Plug`` but not to the
    schema registry of this process. The schemas then cannot be introspected
    here (``HasAPI``, ``GetAppliedSchemas``, ``FindAppliedAPIPrimDefinition``,
    see :func:`schemas_known`), but applying them by name and every file
    written are the same, and any process that registers the plugin in time
    (``import hairgi`` before opening a stage, or ``PXR_PLUGINPATH_NAME`` set
    to :func:`plugin_path`) sees them in those files.
    """
    global _registered
    if _registered:
        return
    if Plug.Registry().GetPluginWithName(PLUGIN_NAME) is None:
        Plug.Registry().RegisterPlugins(plugin_path())
    _registered = True


def schemas_known() -> bool:
    """True when this process's ``Usd.SchemaRegistry`` has both prim definitions."""
    registry = Usd.SchemaRegistry()
    return all(registry.FindAppliedAPIPrimDefinition(name) is not None for name in (POINTS_API, MESH_API))


def apply_points_api(prim) -> None:
    """Records ``HairGIPointsAPI`` in the ``apiSchemas`` of an output ``Points`` prim.

    Call it after the prim's primvars are created: once the schema is known, a
    primvar it declares exists (valid, without a value) before it is authored,
    and code that creates primvars only when ``GetPrimvar`` finds none would
    then leave the authored ``interpolation`` out.
    """
    _apply(prim, POINTS_API)


def apply_mesh_api(prim) -> None:
    """Records ``HairGIMeshAPI`` in the ``apiSchemas`` of a receiving mesh's ``over``.

    Same order as :func:`apply_points_api`: after the primvars are created.
    """
    _apply(prim, MESH_API)


def _apply(prim, name) -> None:
    global _warned
    if not prim or not prim.IsValid():
        raise ValueError(f"cannot apply {name}: invalid prim {prim}")
    register()
    if not _warned and not schemas_known():
        _warned = True
        warnings.warn(
            f"hairgi: USD's schema registry was built before hairgi registered {POINTS_API} and {MESH_API} "
            f"(a stage was opened before `import hairgi`): outputs still carry them, but this process "
            f"cannot introspect them. Import hairgi first, or set PXR_PLUGINPATH_NAME={plugin_path()}",
            RuntimeWarning,
            stacklevel=3,
        )
    # AddAppliedSchema, not ApplyAPI: it needs no TfType, so it works whether or
    # not this process's schema registry knows the schema, and it adds the name
    # only once however many frames are written.
    if name not in prim.GetPrimTypeInfo().GetAppliedAPISchemas():
        if not prim.AddAppliedSchema(name):
            raise RuntimeError(f"{prim.GetPath()}: could not add {name} to apiSchemas")
