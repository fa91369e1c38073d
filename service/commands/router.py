"""`hybrid-predict router`: a Zenoh router for the service and its replays."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from service.cli import HelpFormatter
from service.zenoh_session import add_zenoh_arguments, open_config, zenoh_config

DESCRIPTION = """\
Run a Zenoh router until SIGINT or SIGTERM: services, replays and viewers
connect to it as clients (--mode client --connect ENDPOINT) on one machine or
many. Its --zenoh-config file carries TLS, client certificates (mTLS) and the
access-control list; the README's Operations section has a complete recipe.
With no endpoint it listens on tcp/127.0.0.1:7447.

examples:
  hybrid-predict router --listen tcp/0.0.0.0:7447
  hybrid-predict router --zenoh-config router.json5
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "router", help="run a Zenoh router", description=DESCRIPTION, formatter_class=HelpFormatter
    )
    add_zenoh_arguments(p, "listen")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    args.mode = "router"
    session = open_config(zenoh_config(args), "router")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router: up as {session.zid()}", file=sys.stderr, flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0
