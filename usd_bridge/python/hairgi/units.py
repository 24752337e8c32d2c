"""Lengths whose defaults are physical: given in metres, converted to the
stage's units with its ``metersPerUnit``.

The core takes every length in scene units. Most of its defaults are derived
from the geometry itself (the field radius, the near radius, the mesh spacing,
the fade distance); the two that are not, the width of a hair without
``widths`` and the GI's ``bias``, are set here from a length in metres, so that
the same scene exported in metres and in centimetres gives the same result.
Both metre values are those the defaults had in centimetre scenes (USD's
fallback unit) before they followed the units, so a centimetre scene bakes as
before.
"""

from __future__ import annotations

import math

from pxr import UsdGeom

#: Diameter of a hair without usable ``widths``, metres (0.1 mm: a human hair
#: is 0.05-0.1 mm thick). ``bake.default_width``.
DEFAULT_WIDTH_M = 1e-4
#: How far a receiver moves along its normal before it gathers, and a surfel
#: before it casts its shadow rays, metres (0.01 mm). ``gi.bias``.
DEFAULT_BIAS_M = 1e-5
#: USD's fallback when a stage authors no ``metersPerUnit`` (centimetres).
FALLBACK_METERS_PER_UNIT = 0.01


def meters_per_unit(stage):
    """``(metersPerUnit, authored)``; a missing or unusable value gives USD's fallback."""
    root = stage.GetRootLayer()
    authored = bool(root.pseudoRoot.HasInfo("metersPerUnit"))
    try:
        mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    except (TypeError, ValueError):
        mpu = FALLBACK_METERS_PER_UNIT
    if not (math.isfinite(mpu) and mpu > 0):
        mpu = FALLBACK_METERS_PER_UNIT  # the output layer refuses it later (InputError)
    return mpu, authored


def default_width(stage) -> float:
    """``DEFAULT_WIDTH_M`` in the stage's units."""
    return DEFAULT_WIDTH_M / meters_per_unit(stage)[0]


def fill_defaults(stage, params: dict) -> dict:
    """Sets ``bake.default_width`` and ``gi.bias`` in ``params`` (a dict the
    caller owns) from the metre defaults where the caller left them out.
    Returns what the report says about the scene's units."""
    mpu, authored = meters_per_unit(stage)
    derived = {}
    for stage_key, key, metres in (("bake", "default_width", DEFAULT_WIDTH_M), ("gi", "bias", DEFAULT_BIAS_M)):
        section = params.get(stage_key)
        if section is not None and not isinstance(section, dict):
            continue  # the core refuses it with its own message
        if section is None or key not in section:
            section = dict(section or {})  # the caller's nested dict is left as it was
            section[key] = metres / mpu
            params[stage_key] = section
            derived[f"{stage_key}.{key}"] = {"metres": metres, "scene_units": metres / mpu}
    return {"meters_per_unit": mpu, "meters_per_unit_authored": authored,
            "up_axis": str(UsdGeom.GetStageUpAxis(stage)), "derived": derived}
