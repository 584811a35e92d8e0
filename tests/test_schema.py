"""Schema: the shipped plugin is current, registered on import, and applies with typed attributes."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest
from pxr import Sdf, Usd, UsdGeom

from usd_retarget.usd import schema

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_shipped_schema_is_current():
    pytest.importorskip("jinja2")
    res = subprocess.run([sys.executable, str(ROOT / "schemas" / "generate.py"), "--check"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_apis_apply_to_their_prim_types():
    stage = Usd.Stage.CreateInMemory()
    mesh = UsdGeom.Mesh.Define(stage, "/Body").GetPrim()
    subset = UsdGeom.Subset.Define(stage, "/Body/seg").GetPrim()
    xform = UsdGeom.Xform.Define(stage, "/X").GetPrim()
    assert mesh.CanApplyAPI(schema.BODY_API)
    assert subset.CanApplyAPI(schema.SEGMENT_API)
    assert not xform.CanApplyAPI(schema.BODY_API)
    assert not mesh.CanApplyAPI(schema.SEGMENT_API)
    schema.apply_body_api(mesh)
    schema.apply_segment_api(subset)
    assert mesh.HasAPI(schema.BODY_API) and subset.HasAPI(schema.SEGMENT_API)
    assert "PhysicsMassAPI" in subset.GetAppliedSchemas()
    # schema attributes exist with their fallback values once applied
    assert subset.GetAttribute(schema.WEIGHT).Get() == 1.0
    assert mesh.GetAttribute(schema.DENSITY).Get() == 1000.0


EXPECTED_BODY = {
    schema.TOTAL_MASS: Sdf.ValueTypeNames.Double, schema.DENSITY: Sdf.ValueTypeNames.Double,
    schema.COM: Sdf.ValueTypeNames.Point3d, schema.LINEAR_MOMENTUM: Sdf.ValueTypeNames.Vector3d,
    schema.COM_VELOCITY: Sdf.ValueTypeNames.Vector3d, schema.MARKER_INDICES: Sdf.ValueTypeNames.IntArray,
    schema.MARKER_NAMES: Sdf.ValueTypeNames.TokenArray,
}
EXPECTED_SEGMENT = {
    schema.MASS: Sdf.ValueTypeNames.Double, schema.VOLUME: Sdf.ValueTypeNames.Double,
    schema.COM: Sdf.ValueTypeNames.Point3d, schema.COM_VELOCITY: Sdf.ValueTypeNames.Vector3d,
    schema.WEIGHT: Sdf.ValueTypeNames.Double, schema.VOXEL_COUNT: Sdf.ValueTypeNames.Int,
}


def test_attribute_names_and_types():
    body = schema.schema_attribute_types(schema.BODY_API)
    seg = schema.schema_attribute_types(schema.SEGMENT_API)
    for name, typ in EXPECTED_BODY.items():
        assert body[name] == typ, name
    for name, typ in EXPECTED_SEGMENT.items():
        assert seg[name] == typ, name
    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(schema.SEGMENT_API)
    for rel in (schema.SOURCE_SEGMENT, schema.ADJACENT_SEGMENTS):
        assert definition.GetSchemaRelationshipSpec(rel) is not None
    assert Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(schema.BODY_API) \
        .GetSchemaRelationshipSpec(schema.SOURCE_BODY) is not None


def test_every_attribute_documents_units_or_meaning():
    for api in (schema.BODY_API, schema.SEGMENT_API):
        definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(api)
        for name in definition.GetPropertyNames():
            spec = definition.GetSchemaPropertySpec(name)
            doc = spec.documentation or spec.customData.get("userDocBrief", "")
            assert len(doc.strip()) > 20, name


def test_attribute_helper_creates_typed_attribute():
    stage = Usd.Stage.CreateInMemory()
    subset = UsdGeom.Subset.Define(stage, "/M/s").GetPrim()
    attr = schema.attribute(subset, schema.COM_ACCELERATION)
    assert attr.GetTypeName() == Sdf.ValueTypeNames.Vector3d
    with pytest.raises(KeyError):
        schema.attribute(subset, "retarget:nope")


def test_plugin_path_is_the_shipped_folder():
    path = pathlib.Path(schema.plugin_path())
    assert (path / "plugInfo.json").is_file() and (path / "generatedSchema.usda").is_file()
