"""``finger-edge``: the agent that runs on the finger's Raspberry Pi.

Subcommands live in ``finger_edge/commands/<name>.py``; each module defines
``add_parser(subparsers)`` and keeps heavy imports (opencv, picamera2, gpiozero)
inside its command function so ``--help`` stays fast. A subcommand whose
module does not exist yet is simply absent from the help.

    finger-edge --help
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

from protocol.settings import ConfigError

SUBCOMMANDS = ("run", "flash", "status")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="finger-edge", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        module_name = f"finger_edge.commands.{name}"
        if importlib.util.find_spec(module_name) is None:
            continue
        importlib.import_module(module_name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"finger-edge {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
