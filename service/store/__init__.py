"""The job store: SQLAlchemy 2 tables, Alembic migrations, and one transaction per state transition.

The store, not the broker, is the source of truth for every job.
"""
