"""The command line's own parts: its parser, its argument checks, the configs it
builds (``blender_templates.cli`` is the entry)."""
