"""The daemon's subcommands: ``avatar-server serve`` and ``avatar-server record OUT``.

Flags map one to one onto the config (a flag wins over the file); with no
``--config`` the built-in default scene is served (docs/config.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config (docs/config.md); default: the built-in scene")
    p.add_argument("--host", help="listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="listen port (default 8765; 0 picks a free one)")
    p.add_argument("--pid-file", metavar="FILE", help="write the daemon's pid here while it runs")


def add_daemon_commands(sub) -> None:
    """Register ``serve`` and ``record`` on the top-level subparsers."""
    s = sub.add_parser("serve", help="run the daemon: solve avatars and stream them over websockets")
    _common(s)
    s.set_defaults(func=cmd_serve)
    r = sub.add_parser("record", help="serve, and record every raw sensor sample received to OUT")
    r.add_argument("output", metavar="OUT", help="the recording to write (.avrec; one per avatar if several)")
    _common(r)
    r.set_defaults(func=cmd_record)


def _config(args: argparse.Namespace, record: Path | None = None):
    from .config import default_config, load_config

    cfg = load_config(args.config) if args.config else default_config()
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port),
                                   ("pid_file", Path(args.pid_file) if args.pid_file else None),
                                   ("record", record)) if v is not None}
    return cfg.with_overrides(**overrides), overrides


def cmd_serve(args: argparse.Namespace) -> int:
    from .server import run

    cfg, overrides = _config(args)
    return run(cfg, overrides)


def cmd_record(args: argparse.Namespace) -> int:
    from .server import run

    cfg, overrides = _config(args, Path(args.output))
    return run(cfg, overrides)
