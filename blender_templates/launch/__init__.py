"""Shards in parallel, as local processes (``python -m blender_templates.launch``) or
Ray tasks (``launch.ray_tasks``), then one merge."""
