"""HTTP denoise service (FastAPI): temporal sessions, EXR in and out. See `server.app.create_app`."""

from server.app import create_app
from server.config import ServerConfig

__all__ = ["create_app", "ServerConfig"]
