"""User-facing errors: one line that names the file or value and what was expected.

Command-line entry points wrap their main in :func:`cli_main`, which prints the message of an
:class:`InputError` on one line to stderr and exits with status 2, without a traceback.
"""

from __future__ import annotations

import functools
import sys
from typing import Callable


class InputError(ValueError):
    """Bad input from a user: a missing or malformed file, a wrong shape, an absurd value."""


def cli_main(main: Callable[..., int | None]) -> Callable[..., int]:
    """Decorate a CLI ``main``: InputError -> one-line message on stderr and exit code 2."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs) -> int:
        try:
            rc = main(*args, **kwargs)
        except InputError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("error: interrupted", file=sys.stderr)
            return 130
        return 0 if rc is None else int(rc)

    return wrapper
