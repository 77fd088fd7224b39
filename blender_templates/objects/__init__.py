"""The objects to render: where meshes come from (``mesh_source``), the training set,
procedural and built-in shapes, mesh measurements (numpy; ``builtin`` uses bpy)."""
