"""The nr2 batch depth service: HTTP API, job store, object storage, queues and retention.

Nothing here runs the depth engine itself; the worker (``worker``) does, through
``mvs.pipeline.reconstruct``. Nothing here imports ``worker`` either: the worker imports this
package's job store, object storage, settings, logs and queue, and the in-process executor is handed
to the API by its caller (``nr2 serve``). See docs/ARCHITECTURE.md.
"""
