"""The ``dragonfly`` command (argparse, exit codes, reports): the application on top of the core's rooms."""

from .commands import build_parser, load_model, main

__all__ = ["build_parser", "load_model", "main"]
