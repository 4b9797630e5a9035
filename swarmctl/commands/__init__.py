"""One module per ``swarmctl`` subcommand: ``add_arguments(parser)`` and ``run(args) -> int``."""
