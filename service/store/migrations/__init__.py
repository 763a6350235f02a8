"""Alembic migrations of the job store (run by ``service.store.db.Database.migrate``)."""
