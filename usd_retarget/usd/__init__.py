"""USD in and out: reading animations and rest meshes, UsdSkel input, writing layers (all authoring), the schema, atomic files."""
