"""``python -m services.health zenoh [ENDPOINT] | http URL``: a healthcheck that needs no curl.

Compose healthchecks and the local launcher (``services.up``) run this same command, so a service is
"healthy" by one definition in containers and in local runs, and the image needs no extra tools.

* ``zenoh [ENDPOINT]``: exit 0 when a Zenoh router answers at ENDPOINT (default: ``ZENOH_CONNECT``,
  with ``ZENOH_USER`` / ``ZENOH_PASSWORD`` when the router wants authentication). A client session
  is opened with a short connect timeout and must see at least one router.
* ``http URL``: exit 0 when ``GET URL`` answers 200 (e.g. ``http://127.0.0.1:8080/readyz``).

Exit 1 otherwise, with one line on stderr saying why.
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.error
import urllib.request

import zenoh

from proto.zenoh_session import ZenohSettings, zenoh_config


def zenoh_ok(endpoint: str | None, timeout_s: float) -> tuple[bool, str]:
    """Whether a client session to ``endpoint`` (or ``ZENOH_CONNECT``) sees a router within the timeout.

    The shared helper retries forever (right for services, wrong for a probe), so the connect timeout
    and exit-on-failure are overridden here.
    """
    settings = ZenohSettings()
    # listen=[]: in the router's own environment ZENOH_LISTEN names the port the router already holds.
    update: dict[str, object] = {"mode": "client", "listen": []}
    if endpoint:
        update["connect"] = [endpoint]
    settings = settings.model_copy(update=update)
    config = zenoh_config(settings)
    timeout_ms = max(1, int(timeout_s * 1000))
    config.insert_json5(
        "connect/timeout_ms", json.dumps({"router": timeout_ms, "peer": timeout_ms, "client": timeout_ms})
    )
    config.insert_json5("connect/exit_on_failure", json.dumps({"router": True, "peer": True, "client": True}))
    try:
        session = zenoh.open(config)
    except Exception as error:  # zenoh raises ZError; any failure means "not healthy"
        return False, f"no Zenoh router at {','.join(settings.connect)}: {error}"
    try:
        routers = list(session.info.routers_zid())
    finally:
        session.close()
    if not routers:
        return False, f"connected to {','.join(settings.connect)} but it is not a router"
    return True, f"router {routers[0]} at {','.join(settings.connect)}"


def http_ok(url: str, timeout_s: float) -> tuple[bool, str]:
    """Whether ``GET url`` answers 200 within the timeout (any other status or error is unhealthy)."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            status = response.status
    except urllib.error.HTTPError as error:
        return False, f"{url} answered {error.code}"
    except (urllib.error.URLError, OSError) as error:
        return False, f"{url} unreachable: {error}"
    return status == 200, f"{url} answered {status}"


def main(argv: list[str] | None = None) -> int:
    common = argparse.ArgumentParser(add_help=False)  # given after the kind: `zenoh --timeout 1`
    common.add_argument("--timeout", type=float, default=3.0, help="seconds to wait (default 3)")
    common.add_argument("--quiet", action="store_true", help="print nothing on success")
    parser = argparse.ArgumentParser(prog="python -m services.health", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="kind", required=True)
    zenoh_parser = sub.add_parser("zenoh", help="a Zenoh router is reachable", parents=[common])
    zenoh_parser.add_argument("endpoint", nargs="?", default=None, help="default: ZENOH_CONNECT")
    http_parser = sub.add_parser("http", help="an HTTP URL answers 200", parents=[common])
    http_parser.add_argument("url")
    args = parser.parse_args(argv)
    if args.kind == "zenoh":
        ok, message = zenoh_ok(args.endpoint, args.timeout)
    else:
        ok, message = http_ok(args.url, args.timeout)
    if not ok:
        print(f"unhealthy: {message}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"healthy: {message}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
