"""``fabloop bench ...``: each benchmark lives in fabloop/bench/<name>.py and registers itself here."""

import typer

from fabloop.bench import compare, dashboard, flood, load, optimizer, planner, service, sim, suite, transfer

app = typer.Typer(no_args_is_help=True)

optimizer.register(app)  # bench optimizer
sim.register(app)  # bench sim
service.register(app)  # bench service
planner.register(app)  # bench planner
compare.register(app)  # bench compare, bench report
dashboard.register(app)  # bench dashboard
suite.register(app)  # bench suite
load.register(app)  # bench load
flood.register(app)  # bench flood
transfer.register(app)  # bench transfer
