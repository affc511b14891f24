"""The command line (entry point ``cfdeploy.cli.app:entry``): one module per command group.

Each module registers its commands on the one typer app (``cfdeploy.cli.app``)
as it is imported, so this import's order is the order ``cfdeploy --help``
lists them in (commands first, then the ``models`` group).
"""

from cfdeploy.cli import sim, train, sweep, models, fly, emulate, report, bench, replay, calibrate  # noqa: F401  # isort: skip
