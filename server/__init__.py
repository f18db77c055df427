"""HTTP denoise service (FastAPI): temporal sessions, EXR or raw frames in and out. See `server.app.create_app`.

The app is imported on first use, so ``server.rawframe`` (the raw body format's encoder and decoder)
can be imported by a client without FastAPI.
"""

__all__ = ["create_app", "ServerConfig"]


def __getattr__(name: str):
    if name == "create_app":
        from server.app import create_app

        return create_app
    if name == "ServerConfig":
        from server.config import ServerConfig

        return ServerConfig
    raise AttributeError(f"module 'server' has no attribute {name!r}")
