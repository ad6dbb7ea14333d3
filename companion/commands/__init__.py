"""The ``companion`` subcommands, apart from the daemon's stages: one module per command, or a package
where the command's own code drives the simulator (``bench``, ``eval``).

Each exposes ``configure_parser(parser)`` and ``run(args) -> int`` over library code (``companion.logs``,
``companion.evaluation``, the daemon's modules, ``sitl``); ``companion.cli`` wires them and imports one
only when its command runs. Only here and in ``companion/sources/`` may ``companion`` import ``sitl``.
"""
