"""The simulated world as a library: the procedural city with its helipad (``world.scene``) and the
downward camera that renders it (``world.camera``).

The sim service flies in it; the dataset tools, the recorder and the tests use it too, so it lives
beside ``common`` and ``detector`` rather than inside a service (services never import each other).
"""
