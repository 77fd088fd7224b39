"""Template banks: the template list and its shards, the object checks, the render
loop."""
