"""Navigation: the paper's workflow closed-loop against the simulated world, and its protocols.

Composes ``retnav.sim`` (the world), a ``retnav.model`` predictor, ``retnav.geometry``,
``retnav.control`` and ``retnav.tracking``; nothing below it imports it.
"""
