"""The worker: runs depth jobs from the queue (Celery or the in-process executor).

``worker.pipeline.run_job`` is a plain function (tests call it without Celery);
``worker.celery_app`` wraps it in the Celery task ``nr2.run_job``.
"""
