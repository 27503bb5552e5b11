"""Entry point of the ``mrnetvlad`` command.

Each subcommand lives in its own module under :mod:`mrnetvlad.cli` and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a function taking the parsed
arguments. Subcommands only parse and call library pipelines; they hold no logic of their own.
Settings reach a pipeline's config through :func:`mrnetvlad.cli.common.conf_from_args`; every
``--help`` shows the defaults.

Progress bars are drawn only when stderr is a terminal: elsewhere (a log file, CI, a pipe) they
are disabled, so logs hold no carriage returns or escape codes. On a terminal, log lines are
written above the bars, and open bars are closed before an error line so that it starts a line
of its own.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import sys
from collections.abc import Iterator

from mrnetvlad import __version__
from mrnetvlad.cli.common import EXPLICIT, Parser, explicit_dests
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import OUT_OF_SPACE

# Module names under mrnetvlad.cli, in the order they are listed in --help.
COMMAND_MODULES = [
    "demo",
    "extract",
    "evaluate",
    "pairs",
    "rank",
    "export_predictions",
    "recall",
    "compare",
    "plot",
    "table",
    "train",
    "cluster",
    "fit_pca",
    "convert",
    "export",
    "map",
    "serve",
]


def build_parser() -> Parser:
    """The full argument parser with every subcommand registered."""
    parser = Parser(
        prog="mrnetvlad",
        description="MultiRes-NetVLAD visual place recognition: extract descriptors, "
        "evaluate Recall@N, train.",
    )
    parser.add_argument("--version", action="version", version=f"mrnetvlad {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks for errors (for bug reports)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"mrnetvlad.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (also used as ``sys.exit`` status)."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    setattr(args, EXPLICIT, explicit_dests(parser, argv))  # so --config YAML yields to given flags
    # Our own progress messages at INFO; third-party libraries (faiss, PIL) stay at WARNING.
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    logging.getLogger("mrnetvlad").setLevel(logging.DEBUG if args.debug else logging.INFO)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with progress_bars(_is_terminal(sys.stderr)):
            result = args.func(args)
    except MRNetVLADError as err:
        if args.debug:
            raise
        print(f"mrnetvlad {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"mrnetvlad {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `mrnetvlad map info M | head -1`: the reader left; no traceback
        if args.debug:
            raise
        with contextlib.suppress(OSError, ValueError):  # and none at exit, when stdout is flushed again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # as a shell reports SIGPIPE
    except OSError as err:  # after BrokenPipeError, one of them
        if args.debug or err.errno not in OUT_OF_SPACE:
            raise
        # a write outside io.atomic_path (a library's own file): one line, as for every other bad input
        where = f" ({err.filename})" if err.filename else ""
        print(f"mrnetvlad {args.command}: error: {os.strerror(err.errno).lower()}{where}; free some space and run it "
              "again", file=sys.stderr)
        return 2
    return int(result) if isinstance(result, int) else 0


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


@contextlib.contextmanager
def progress_bars(terminal: bool) -> Iterator[None]:
    """Inside the block, tqdm bars are drawn only on a ``terminal``; on one, log records go
    through ``tqdm.write`` (above the bars) and any bar still open at an error is closed first."""
    from tqdm import std

    if terminal:
        from tqdm.contrib.logging import logging_redirect_tqdm

        try:
            with logging_redirect_tqdm():
                yield
        finally:
            for bar in list(getattr(std.tqdm, "_instances", ())):
                bar.close()  # the error (or the shell prompt) then starts on its own line
        return
    original = vars(std.tqdm)["__init__"]  # the raw attribute, restored exactly
    unpatched = std.tqdm.__init__

    def disabled_init(self, *args, **kwargs):
        kwargs["disable"] = True
        unpatched(self, *args, **kwargs)

    std.tqdm.__init__ = disabled_init
    try:
        yield
    finally:
        std.tqdm.__init__ = original


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
