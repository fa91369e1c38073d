"""Zenoh sessions for the networked commands.

Every networked command takes the same options (`add_zenoh_arguments`):
`--zenoh-config FILE` is a Zenoh JSON5 configuration passed to Zenoh as is, so
TLS, authentication and access control are Zenoh's own; `--mode`, `--connect`
and `--listen` override the file's values (a `--connect` or `--listen` given
replaces the file's whole endpoint list).

Closed by default: a session talks only to the endpoints it is given.
Multicast scouting is off unless `--discovery` is given (a config file that
enables it needs `--discovery` too), and a session listens only where
`--listen` (or the file) says. With no endpoint at all, the service listens
on DEFAULT_ENDPOINT (tcp/127.0.0.1:7447, this machine only) and the other
commands connect to it, so `serve` and `replay` in two shells find each other
and nothing else does.

`loopback_config(port, listen)` is the one-machine setup of the tests and of
commands that run a publisher and a service in one process: multicast scouting
off, one side listening on tcp/127.0.0.1:PORT, the other connecting to it.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
from pathlib import Path
from typing import Final, Literal

import zenoh

from service.errors import UserError

MODES: Final = ("peer", "client", "router")
DEFAULT_ENDPOINT: Final = "tcp/127.0.0.1:7447"
EndpointRole = Literal["listen", "connect"]
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")
_JSON5_MESSAGE = re.compile(r'Json5Err\(Message \{ msg: "(?P<msg>.*)", location: .*\}\)', re.S)


def add_zenoh_arguments(parser: argparse.ArgumentParser, default_role: EndpointRole) -> None:
    """The options of the module docstring; `default_role` says what the
    command does with DEFAULT_ENDPOINT when given no endpoint."""
    parser.set_defaults(zenoh_default_role=default_role)
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="Zenoh session mode (default: the file's, else peer)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 configuration (TLS, auth, access control...); "
        "the options above override it",
    )
    group.add_argument(
        "--discovery",
        action="store_true",
        help="find other Zenoh sessions by multicast scouting (off by default: only "
        f"the endpoints given are used; with none, {default_role} on {DEFAULT_ENDPOINT})",
    )


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error without the Rust source locations and wrappers it carries."""
    text = _RUST_LOCATION.sub("", str(exc)).strip()
    match = _JSON5_MESSAGE.search(text)
    return match["msg"] if match else text


def _insert(config: zenoh.Config, key: str, value: str | list[str] | bool, option: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        shown = " ".join(value) if isinstance(value, list) else value
        raise UserError(f"{option} {shown}: {zenoh_error_text(exc)}") from None


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """The configuration the options describe (module docstring)."""
    path: Path | None = getattr(args, "zenoh_config", None)
    if path is None:
        config = zenoh.Config()
    else:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise UserError(f"--zenoh-config {path}: cannot read it ({exc.strerror})") from None
        except UnicodeDecodeError:
            raise UserError(f"--zenoh-config {path}: not UTF-8 text") from None
        try:
            config = zenoh.Config.from_json5(text)
        except zenoh.ZError as exc:
            raise UserError(f"--zenoh-config {path}: {zenoh_error_text(exc)}") from None
    if getattr(args, "mode", None) is not None:
        _insert(config, "mode", args.mode, "--mode")
    connect, listen = getattr(args, "connect", None), getattr(args, "listen", None)
    if path is None and not connect and not listen:
        if getattr(args, "zenoh_default_role", "connect") == "connect":
            connect = [DEFAULT_ENDPOINT]
        else:
            listen = [DEFAULT_ENDPOINT]
    if connect:
        _insert(config, "connect/endpoints", list(connect), "--connect")
    if listen:
        _insert(config, "listen/endpoints", list(listen), "--listen")
    elif path is None:
        _insert(config, "listen/endpoints", [], "--listen")  # Zenoh's peer would listen on all
    discovery = bool(getattr(args, "discovery", False))
    _insert(config, "scouting/multicast/enabled", discovery, "--discovery")
    return config


def open_config(config: zenoh.Config, what: str = "zenoh") -> zenoh.Session:
    """zenoh.open, with a failure as a UserError."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise UserError(f"{what}: cannot open a session: {zenoh_error_text(exc)}") from None


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """Open the session the command-line options describe; UserError if it fails."""
    return open_config(zenoh_config(args))


def loopback_config(port: int, listen: bool) -> zenoh.Config:
    """A peer on 127.0.0.1 only: multicast scouting off; `listen` listens on
    tcp/127.0.0.1:PORT and opens nothing else, otherwise connects to it."""
    endpoint = f"tcp/127.0.0.1:{int(port)}"
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    # open() waits up to this long for the connection (Zenoh's default, 500 ms, is
    # often spent in full on loopback even though the link is up in a millisecond)
    config.insert_json5("scouting/delay", "50")
    config.insert_json5("listen/endpoints", json.dumps([endpoint] if listen else []))
    config.insert_json5("connect/endpoints", json.dumps([] if listen else [endpoint]))
    return config


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the OS's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
