"""What every command-line entry point shares: a user's mistake ends in one ``error:`` line, status 2.

A mistake the user can correct (a missing or unreadable file, a folder of the wrong layout, a bad
config or ``--set`` override, a corrupt or foreign checkpoint, nothing to resume) raises
:class:`UserError` (``configs.ConfigError`` is one) with a message that names the thing and says
what to do. An entry point's ``main(argv)`` is wrapped by :func:`entry_point`, which prints that
message as ``error: <message>`` on stderr and exits with status 2, as argparse does for a usage
error (``SystemExit(2)``, in a test too). Any other exception is a bug and keeps its traceback.

This module imports only the standard library, so that every entry point (``train.py``,
``eval.py``, ``python -m data.synthetic``, ``python -m data.export_frames``, ``bench/``) and
``configs`` can import it.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import sys
from collections.abc import Callable, Iterator
from typing import TypeVar

T = TypeVar("T")
EXIT_USER_ERROR = 2


class UserError(Exception):
    """A mistake the user can correct; the message names the thing and says what to do."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are :class:`UserError` (one line, status 2)."""

    def error(self, message: str):
        raise UserError(f"{self.prog}: {message} (see {self.prog} --help)")


@contextlib.contextmanager
def blame_user(*types: type[BaseException]) -> Iterator[None]:
    """Inside, an exception of ``types`` is the user's input being wrong: re-raised as UserError.

    For the checks of code that raises standard exceptions with clear messages, such as the dataset
    loaders (``FileNotFoundError`` / ``ValueError`` naming the file and what was expected). Keep the
    block to the call that reads the user's input, so that the same types raised by a bug elsewhere
    keep their traceback.
    """
    try:
        yield
    except types as e:
        raise UserError(str(e)) from e


def entry_point(main: Callable[..., T]) -> Callable[..., T]:
    """Wrap ``main(argv)``: a :class:`UserError` is printed as ``error: ...`` (one line) on stderr
    and raises ``SystemExit(2)``; what ``main`` returns and any other exception pass through."""

    @functools.wraps(main)
    def run(argv: list[str] | None = None) -> T:
        try:
            return main(argv)
        except UserError as e:
            message = " ".join(str(e).split()) or type(e).__name__
            print(f"error: {message}", file=sys.stderr, flush=True)
            raise SystemExit(EXIT_USER_ERROR) from None

    return run
