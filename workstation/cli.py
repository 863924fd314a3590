"""``tfm-workstation``: everything that runs on the lab PC.

Subcommands live in ``workstation/commands/<name>.py``; each module defines
``add_parser(subparsers)`` and keeps heavy imports (torch, mujoco, rerun)
inside its command function so ``--help`` stays fast. A subcommand whose
module does not exist yet is simply absent from the help.

    tfm-workstation --help
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

from protocol.settings import ConfigError

SUBCOMMANDS = ("bridge", "run", "record", "train", "eval", "experiment", "demo", "bench", "sim")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tfm-workstation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        module_name = f"workstation.commands.{name}"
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
        print(f"tfm-workstation {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
