"""The `kama` command line: thin wrappers over the library (parse, validate, call, report).

Exit codes:
    0  success
    1  a bug in kama (the traceback is printed)
    2  bad input: a bad argument or an unusable input file (one line, `kama <cmd>: error: ...`)
    3  `kama fit`: every frame failed (outputs written, with the reasons in summary.json);
       `kama batch`: some items failed (the others written; reasons in OUT_DIR/manifest.jsonl)
    130  interrupted (Ctrl-C); the output folder is left as it was

`-v/--verbose` (before or after the sub-command) logs more and prints the traceback of errors.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback

# each command lives in kama.commands.<module> with add_parser(subparsers) and run(args) -> int
COMMANDS = ["fit", "bodies", "keypoints_cmd", "pose_demo", "image", "video", "multiview", "eval", "prior", "view", "batch"]

EXIT_BUG, EXIT_INPUT, EXIT_ALL_FAILED, EXIT_INTERRUPTED = 1, 2, 3, 130

# Errors that mean "the input is unusable", not "kama is broken": kama's validation raises
# InputError (a ValueError; some library checks still raise plain ValueError), and the OS errors
# are about the user's paths. Everything else (KeyError, TypeError, ...) is a bug.
INPUT_ERRORS = (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


class KamaArgumentParser(argparse.ArgumentParser):
    """argparse with its errors on one line (`kama fit: error: ...`), exit code 2."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = KamaArgumentParser(
        prog="kama",
        description="3D body keypoints or a photo -> posed, shaped body mesh in camera space (KAMA).",
        epilog="exit codes: 0 ok, 1 bug, 2 bad input, 3 every frame failed (kama fit), 130 interrupted",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log more; show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=KamaArgumentParser)
    for name in COMMANDS:
        module = importlib.import_module(f"kama.commands.{name}")
        module.add_parser(sub)
    _verbose_everywhere(parser)
    return parser


def _verbose_everywhere(parser: argparse.ArgumentParser) -> None:
    """Accept -v after the sub-command too (SUPPRESS: an absent flag keeps the main parser's)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                               help="log more; show tracebacks of errors")
                _verbose_everywhere(p)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a bad argument (2, message printed)
        return int(exc.code or 0)
    verbose = bool(getattr(args, "verbose", False))
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    name = f"kama {args.command}"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if verbose:
            traceback.print_exc()
        print(f"{name}: interrupted; the output folder was left as it was", file=sys.stderr)
        return EXIT_INTERRUPTED
    except INPUT_ERRORS as exc:
        if verbose:
            traceback.print_exc()
        message = " ".join(str(exc).split("\n")) or type(exc).__name__
        print(f"{name}: error: {message}", file=sys.stderr)
        return EXIT_INPUT
    except Exception:
        traceback.print_exc()
        print(f"{name}: internal error (a bug in kama; please report it with the traceback above)", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
