"""The ``compass`` command: ``compass train``, ``enjoy``, ``eval``, ``demo``, ``export`` and ``fleet``."""

from __future__ import annotations

import sys

COMMANDS = {
    "train": "compass_sb3.train",
    "enjoy": "compass_sb3.enjoy",
    "eval": "compass_sb3.evaluation",
    "demo": "compass_sb3.demo",
    "export": "compass_sb3.export",
    "fleet": "compass_sb3.fleet",
}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        names = ", ".join(COMMANDS)
        raise SystemExit(f"usage: compass {{{names}}} [options]   (compass <command> --help for each)")
    import importlib

    importlib.import_module(COMMANDS[argv[0]]).main(argv[1:])


if __name__ == "__main__":
    main()
