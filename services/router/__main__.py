"""`python -m hfmpc.services.router [flags of hfmpc router]`: bad input → one line on stderr, exit 2."""
from __future__ import annotations

import argparse
import sys

from hfmpc.common.errors import InputError
from hfmpc.services.router.cli import add_arguments, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hfmpc.services.router", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except InputError as exc:
        print(f"router: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
