"""The ``hst`` command: a module per command (its ``add_parser`` and ``cmd_*``), what they share in
``_common``."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import warnings

from ..data.schema import DataFormatError
from . import calibrate, compare, data, demo, deploy, evaluation, pose, study, train


def _versions() -> str:
    import platform

    import torch

    from .. import __version__

    return f"hst (hstorch) {__version__}, torch {torch.__version__}, Python {platform.python_version()}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hst", description="Human Scene Transformer toolkit")
    p.add_argument("-v", "--verbose", action="store_true", help="log what readers infer (dt, ...)")
    p.add_argument("--version", action="version", version=_versions())
    sub = p.add_subparsers(dest="command", required=True)

    demo.add_parser(sub)
    evaluation.add_parser(sub)
    compare.add_parser(sub)
    calibrate.add_parser(sub)
    train.add_parser(sub)
    deploy.add_parser(sub)
    data.add_parser(sub)
    pose.add_parser(sub)
    study.add_parser(sub)
    return p


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  line: str | None = None) -> str:
    """A warning as the CLI prints it: its message (no source file, no code line)."""
    return f"warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    shown, warnings.formatwarning = warnings.formatwarning, _warning_line
    try:
        return args.func(args)
    except BrokenPipeError:  # `hst ... | head`: the reader has what it wanted
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - so that the exit's flush does not fail again
        return 0
    except (DataFormatError, OSError, ValueError) as e:  # OSError: a file or folder that is missing or unwritable
        print(f"hst {args.command}: error: {e}", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = shown  # main() called from Python (tests, notebooks) leaves it as it was


__all__ = ["build_parser", "main"]
