"""Recordings as a library: MCAP files (``recording.mcap_file``), Foxglove's well-known schemas
(``recording.foxglove``), JSON Schemas of the messages (``recording.schemas``) and which message
type each key carries (``recording.channels``).

``services.recorder`` writes them, ``services.viewer`` and ``experiments.landing.replay_mcap`` read
them; services never import each other, so what they share lives here.
"""
