"""`omnieqa serve`: a memory service that takes streamed 360-degree frames and answers questions any time.

Its names load on first use, so `omnieqa serve` can refuse a bad --host/--token (`auth.py`) before FastAPI,
uvicorn or a model is imported."""

from .._exports import lazy_getattr

_WHERE = {"ServeConfig": ".core", "Service": ".core", "create_app": ".app", "serve": ".app"}
__all__ = list(_WHERE)
__getattr__ = lazy_getattr(__name__, _WHERE)
