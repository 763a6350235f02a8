"""The HTTP API (FastAPI). ``create_app`` builds it; routers live in ``service.api.routes``."""
