"""The top: ``make demo`` (``python -m evpr.demo``), which runs every stage of the product on a
simulated route: simulate, train, export, index, serve, and the replay over HTTP
(``run``: the stages; ``replay``, ``calibration``, ``map_scale``: the replays and their
report blocks).
"""
