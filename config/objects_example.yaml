# Example object set for `load_registry("config/objects_example.yaml")` (any trimesh-loadable mesh: .ply .obj .stl).
# Mesh paths are relative to this file; units (m or mm) are required; symmetry defaults to "none"
# (classes: none, cylinder, rotational, box, cuboid, front_back; axis conventions in spore_core/objects/symmetry.py).
objects:
  - {id: 1, name: example_box, mesh: meshes/example_box_mm.ply, units: mm, symmetry: box}
  - {id: 2, name: example_can, mesh: meshes/example_can_m.stl, units: m, symmetry: cylinder}
