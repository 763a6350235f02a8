"""The nr2 batch depth service: HTTP API, job store, object storage, queues and retention.

Nothing here runs the depth engine itself; the worker (``worker``) does, through
``mvs.pipeline.reconstruct``.
"""
