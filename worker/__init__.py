"""The worker: runs depth jobs from the queue (Celery or the in-process executor).

``worker.pipeline.run_job`` is a plain function (tests call it without Celery);
``worker.celery_app`` wraps it in the Celery task ``nr2.run_job``; ``worker.inprocess`` runs it on
threads of the API process. The worker imports the service's shared core (``service.store``,
``service.storage``, ``service.settings``, ``service.logs``, ``service.queues``), never the reverse.
"""
