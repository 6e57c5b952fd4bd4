"""The `msbot` command. Each package contributes its subcommands through the "msbot.commands" entry-point group
(see pyproject.toml), so the collector never imports the packages that build on it."""
from __future__ import annotations

import argparse
import errno
import os
import sys
from importlib.metadata import entry_points

from ..errors import UserError
from ..version import __version__
from . import annotate, collect, dataset, devices, export, imports, stages
from .parsing import GROUPS, Parser


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="msbot", description="Record, label, review and learn from multi-sensory robot demonstrations.")
    parser.add_argument("--version", action="version", version=f"msbot {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    GROUPS.clear()
    for own in (dataset, annotate, collect, devices, export, imports, stages):
        own.register(sub)
    for ep in sorted(entry_points(group="msbot.commands"), key=lambda e: e.name):
        ep.load()(sub)
    # help lines sorted so `msbot --help` reads as a list
    sub._choices_actions.sort(key=lambda a: a.dest)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args) or 0
    except UserError as e:
        print(f"msbot: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("msbot: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as e:   # a write refused or failed below the checks: say where, in one line
        if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT):
            print(f"msbot: error: {e.filename or 'a file'}: {e.strerror}", file=sys.stderr)
            return 2
        if os.environ.get("MSBOT_DEBUG"):
            raise
        print(f"msbot: internal error: {type(e).__name__}: {e} (rerun with MSBOT_DEBUG=1 for details)",
              file=sys.stderr)
        return 1
    except Exception as e:  # no traceback reaches a user; MSBOT_DEBUG=1 shows it
        if os.environ.get("MSBOT_DEBUG"):
            raise
        print(f"msbot: internal error: {type(e).__name__}: {e} (rerun with MSBOT_DEBUG=1 for details)",
              file=sys.stderr)
        return 1
