"""`run(config)`: what ``svgf serve`` does: open the device (fail fast on a bad spec), run uvicorn."""

from __future__ import annotations

import logging

from server.config import ServerConfig

log = logging.getLogger("svgf.server")


def run(config: ServerConfig, access_log: bool = True) -> None:
    import uvicorn

    from server.app import create_app
    from server.engine import Engine

    if config.log_level.lower() in ("info", "debug", "trace"):
        logging.getLogger("svgf.server").setLevel(logging.INFO)  # start-up line, evictions, device errors
    engine = Engine.open(config.device)  # ValueError/RuntimeError naming the spec and the devices
    if config.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("binding %s: the service is reachable from other machines (auth %s, no TLS)",
                    config.host, "on" if config.tokens else "OFF")
    uvicorn.run(create_app(config, engine=engine), host=config.host, port=config.port,
                log_level=config.log_level.lower(), access_log=access_log, timeout_graceful_shutdown=10)
