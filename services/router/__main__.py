"""`python -m hfmpc.services.router [flags of hfmpc router]`: bad input → one line on stderr, exit 2."""
from __future__ import annotations

import argparse
import sys

from hfmpc.common.service_kit import run_main
from hfmpc.services.router.cli import add_arguments, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.router", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_main("router", parser, argv, run)


if __name__ == "__main__":
    sys.exit(main())
