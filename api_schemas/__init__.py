"""Pydantic v2 schemas of the nr2 HTTP API, shared by the service, the worker and the client.

This package depends on pydantic only: a client can import it without the engine, torch or a
database driver.
"""
