"""Geometry: meshes and their topology, rigid fits, masses and volume moments, centres of mass, deformation."""
