"""One Blender session: scene, camera, lights, materials, mesh import, the render and its
read-back (EXR, outputs, in-plane rotation)."""
