"""Query-scene mode: the query config, random draws, distractors, backgrounds, one
scene's renders and compositing, augmentations, full frames."""
