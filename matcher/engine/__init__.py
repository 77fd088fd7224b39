"""The inference engine: what evaluation and prediction search with.

``engine.Engine`` (one checkpoint's model, the template features of its banks, the
``matcher.search.SearchIndex`` over them), ``estimator.PoseEstimator`` (pose hypotheses for
one image crop, the programmatic entry point) and ``pose`` (rotation from the template,
translation by projective distance). It imports ``data``, ``nets`` and ``search``; never
``evaluation`` or ``prediction``, which both import it.
"""
