"""`omnieqa serve`: a memory service that takes streamed 360-degree frames and answers questions any time."""

from .app import create_app, serve
from .core import ServeConfig, Service

__all__ = ["ServeConfig", "Service", "create_app", "serve"]
