"""The usdRetarget codeless schema: plugin registration, names, and applying the API schemas."""

from __future__ import annotations

import pathlib

from pxr import Plug, Sdf, Usd, UsdPhysics

PLUGIN_DIR = pathlib.Path(__file__).resolve().parents[1] / "plugin" / "usdRetarget"

BODY_API = "RetargetBodyAPI"
SEGMENT_API = "RetargetSegmentAPI"
SKELETON_API = "RetargetSkeletonAPI"
SEGMENT_FAMILY = "retargetSegments"
GROUND_TRUTH_FAMILY = "groundTruthParts"
MARKER_INDICES = "retarget:markerIndices"
MARKER_NAMES = "retarget:markerNames"

# attribute names (see schemas/schema.usda for units and ranges)
TOTAL_MASS = "retarget:totalMass"
DENSITY = "retarget:density"
VOLUME = "retarget:volume"
VOXEL_VOLUME = "retarget:voxelVolume"
VOXEL_SIZE = "retarget:voxelSize"
VOXEL_COUNT = "retarget:voxelCount"
MASS = "retarget:mass"
PRINCIPAL_MOMENTS = "retarget:principalMoments"
PRINCIPAL_AXES = "retarget:principalAxes"
COM = "retarget:com"
COM_VELOCITY = "retarget:comVelocity"
COM_ACCELERATION = "retarget:comAcceleration"
LINEAR_MOMENTUM = "retarget:linearMomentum"
INITIAL_COM = "retarget:initialCom"
INITIAL_LINEAR_MOMENTUM = "retarget:initialLinearMomentum"
GOAL_LINEAR_MOMENTUM = "retarget:goalLinearMomentum"
WEIGHT = "retarget:weight"
RIGID_RESIDUAL = "retarget:rigidResidual"
SEGMENT_FAMILY_ATTR = "retarget:segmentFamily"
SOURCE_BODY = "retarget:sourceBody"
SOURCE_SEGMENT = "retarget:sourceSegment"
ADJACENT_SEGMENTS = "retarget:adjacentSegments"
GROUND_HEIGHT = "retarget:groundHeight"
BELT_VELOCITY = "retarget:beltVelocity"
FLIGHT = "retarget:flight"
CONTACT = "retarget:contact"
JOINT_SEGMENTS = "retarget:jointSegments"
JOINT_LOWER_LIMITS = "retarget:jointLowerLimits"
JOINT_UPPER_LIMITS = "retarget:jointUpperLimits"
JOINT_FIT_RESIDUALS = "retarget:jointFitResiduals"
JOINT_CHANGE_BOUNDS = "retarget:jointChangeBounds"
ANGULAR_MOMENTUM = "retarget:angularMomentum"
INITIAL_ANGULAR_MOMENTUM = "retarget:initialAngularMomentum"
GOAL_ANGULAR_MOMENTUM = "retarget:goalAngularMomentum"

_registered = False


def register() -> None:
    """Register the shipped plugin with USD once; safe to call repeatedly."""
    global _registered
    if _registered:
        return
    Plug.Registry().RegisterPlugins(str(PLUGIN_DIR))
    _registered = True


def plugin_path() -> str:
    """The folder to put on PXR_PLUGINPATH_NAME so usdview/usdcat see the schema."""
    return str(PLUGIN_DIR)


def _schema_definition(name: str):
    register()
    return Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(name)


def apply_body_api(prim: Usd.Prim) -> Usd.Prim:
    """Apply RetargetBodyAPI and UsdPhysics.MassAPI to a mesh prim (spec edits at the edit target)."""
    register()
    prim.ApplyAPI(BODY_API)
    UsdPhysics.MassAPI.Apply(prim)
    return prim


def apply_segment_api(prim: Usd.Prim) -> Usd.Prim:
    """Apply RetargetSegmentAPI and UsdPhysics.MassAPI to a GeomSubset prim."""
    register()
    prim.ApplyAPI(SEGMENT_API)
    UsdPhysics.MassAPI.Apply(prim)
    return prim


def attribute(prim: Usd.Prim, name: str) -> Usd.Attribute:
    """The schema attribute `name` on prim, created with the schema's type if not yet authored."""
    attr = prim.GetAttribute(name)
    if attr and attr.IsAuthored():
        return attr
    for api in (BODY_API, SEGMENT_API, SKELETON_API):
        definition = _schema_definition(api)
        if definition and name in definition.GetPropertyNames():
            spec = definition.GetSchemaAttributeSpec(name)
            return prim.CreateAttribute(name, spec.typeName, custom=False)
    raise KeyError(f"{name} is not a usdRetarget schema attribute")


def schema_attribute_types(api: str) -> dict[str, Sdf.ValueTypeName]:
    """{attribute name: type} of an API schema, from the registered definition."""
    definition = _schema_definition(api)
    out = {}
    for name in definition.GetPropertyNames():
        spec = definition.GetSchemaAttributeSpec(name)
        if spec:
            out[name] = spec.typeName
    return out

