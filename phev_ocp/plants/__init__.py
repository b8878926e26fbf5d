"""Plants: what a controller's decisions are applied to, and the record of what happened.

:mod:`.base` holds the :class:`~.base.Plant` protocol and its log; :mod:`.backward` the backward
plant that steps a planning model (BWD or EXT-BWD).  A forward plant implements the same protocol.
"""
