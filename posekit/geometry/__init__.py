"""Geometry shared by every side: poses, viewpoint spheres, crop cameras, pose errors,
symmetries (numpy only; frames and units in each module)."""
