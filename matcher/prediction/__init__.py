"""Prediction without ground truth: a photo and 2D boxes in, 6D poses, BOP results and overlays
out (``python -m matcher.predict``). ``predictor.Predictor`` is the programmatic entry point."""
