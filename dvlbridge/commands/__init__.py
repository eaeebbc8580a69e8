"""Subcommands of the ``dvlbridge`` command line, one module each.

Each module defines ``add_arguments(parser)`` and ``run(args) -> int``.
"""
