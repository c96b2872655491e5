"""One module per ``stvision`` subcommand: ``HELP``, ``add_arguments(p)``, ``run(args)``."""
