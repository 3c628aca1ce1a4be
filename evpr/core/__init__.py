"""The bottom layer: what every other part of evpr imports and which imports none of them.

Errors (``errors``), atomic writes (``atomic``), GPS geometry and the match radius (``geo``),
content hashes (``hashing``), Recall@N (``recall``), the re-ranked order's scores
(``scoring``) and the networks' input preprocessing (``preprocess``). The standard library,
numpy and OpenCV only; ``tests/test_layers.py`` keeps it so.
"""
