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
    # log_config=None: uvicorn's own loggers (server, access) go through the process's one setup too.
    uvicorn.run("editor_service.app:app", host=args.host, port=args.port, log_config=None)


if __name__ == "__main__":
    main()
