"""Subcommands of the ``vststream`` CLI (composition root: may import everything).

Each module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
"""
