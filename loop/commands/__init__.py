"""The ``stvision simulate`` and ``stvision control`` subcommands (``HELP``,
``add_arguments(p)``, ``run(args)``), registered in the entry-point group
``stvision.commands``."""
