"""The ``companion`` subcommands, one module each, apart from the daemon's stages.

Each module exposes ``configure_parser(parser)`` and ``run(args) -> int`` and is
a thin shell over library code elsewhere in ``companion`` (or ``sitl``);
``companion.cli`` wires them and imports one only when its command runs.
"""
