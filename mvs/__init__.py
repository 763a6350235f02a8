"""nr2's depth engine: scenes, geometry, the NR2-Net network, fusion and metrics.

This package knows nothing of HTTP, queues or databases.
"""

__version__ = "0.1.0"
