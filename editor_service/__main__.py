"""``python -m editor_service [--host H] [--port P]``: run the editor service with uvicorn."""

from __future__ import annotations

import argparse

import uvicorn

from proto.logs import setup_logging


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m editor_service", description=__doc__)
    parser.add_argument("--host", default="0.0.0.0")
    parser.add_argument("--port", type=int, default=8080)
    args = parser.parse_args(argv)
    setup_logging()
    from editor_service.app import create_app

    server: uvicorn.Server | None = None

    def shutdown() -> None:  # a graceful exit with code 0 (a SIGTERM would end in 143 under uvicorn)
        if server is not None:
            server.should_exit = True

    # log_config=None: uvicorn's own loggers (server, access) go through the process's one setup too.
    config = uvicorn.Config(create_app(shutdown=shutdown), host=args.host, port=args.port, log_config=None)
    server = uvicorn.Server(config)
    server.run()


if __name__ == "__main__":
    main()
