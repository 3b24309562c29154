"""Errors a user can cause, and the one way every command reports them.

The loaders, the config and the commands raise `InputError` subclasses for mistakes a user can
make and fix: a bad value, a missing, unreadable or foreign file, an unknown name. Each class is
also the builtin exception a Python caller expects (`InputValueError` is a ValueError,
`InputFileNotFoundError` a FileNotFoundError, ...), so notebooks catch them as usual and see the
same messages as the command line.

Every command's ``main`` is made by `command_main` and goes through `run_command`: an
`InputError` or an OSError (an unwritable folder, a full disk: the environment, not the code)
is printed as one line, ``msf3d COMMAND: error: MESSAGE``, and the command exits with code 2;
Ctrl-C prints one line and exits with 130. Anything else is a bug and keeps its traceback.
``--debug`` (or the environment variable ``MSF3D_DEBUG=1``) shows the traceback of every error.
"""

from __future__ import annotations

import argparse
import os
import sys

DEBUG_ENV = "MSF3D_DEBUG"


class InputError(Exception):
    """Base of the errors a user causes and can fix; the message names the culprit (file,
    field, token, key or value)."""

    def __str__(self) -> str:
        # KeyError's own __str__ quotes the message; every InputError prints it as written
        return str(self.args[0]) if self.args else ""


class InputValueError(InputError, ValueError):
    """A value, a file's content or a combination of options that cannot work."""


class InputFileNotFoundError(InputError, FileNotFoundError):
    """A file or folder the user named (or that a table refers to) does not exist."""


class InputKeyError(InputError, KeyError):
    """An unknown name: config field, split, preset, table or token."""


class NotWritableError(InputError, PermissionError):
    """An output folder that cannot be written (checked before long work starts)."""


def debug_requested(argv=()) -> bool:
    """True when ``--debug`` is among ``argv`` or ``MSF3D_DEBUG`` is set to a true value."""
    env = os.environ.get(DEBUG_ENV, "").strip().lower()
    return "--debug" in argv or env not in ("", "0", "false", "no", "off")


def add_debug_option(p: argparse.ArgumentParser) -> None:
    """``--debug``: tracebacks for user errors too (read by `run_command` from argv)."""
    p.add_argument(
        "--debug",
        action="store_true",
        help=f"show the full traceback of any error (or set {DEBUG_ENV}=1)",
    )


def one_line(err: BaseException) -> str:
    """The message of ``err`` on one line (an OSError's already names its file)."""
    text = " ".join(str(err).split()) or type(err).__name__
    if isinstance(err, OSError) and not isinstance(err, InputError) and err.filename:
        if str(err.filename) not in text:
            text = f"{text}: {err.filename}"
    return text


def run_command(prog: str, body, argv=None) -> int:
    """Run ``body(argv)`` (a command's real main) with the error style of every command.

    Returns body's exit code, 2 after a user error (one line on stderr), 130 after Ctrl-C.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = debug_requested(argv)
    try:
        return int(body(argv) or 0)
    except (InputError, OSError) as err:
        if debug:
            raise
        print(f"{prog}: error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def command_main(prog: str, build_parser, body):
    """A command's ``main(argv=None) -> int``: ``body(args)`` on the arguments parsed by
    ``build_parser()``, after `cli.apply_runtime_options` when the parser has ``--threads``,
    in `run_command`'s error style."""

    def parse_and_run(argv) -> int:
        args = build_parser().parse_args(argv)
        if hasattr(args, "threads"):
            from msf3d_minimal.cli import apply_runtime_options  # (imports torch when used)

            apply_runtime_options(args)
        return body(args)

    def main(argv=None) -> int:
        return run_command(prog, parse_and_run, argv)

    main.__doc__ = (
        f"``{prog}``: exit code 0; 2 after a user error (one line on stderr naming the "
        "culprit); 130 after Ctrl-C."
    )
    return main
