"""The ``fabloop`` command: one typer app, sub-commands registered from the modules beside this one.

Heavy libraries (numpy, pybullet, sqlalchemy) are imported inside command bodies so ``--help`` is quick.
"""

import typer

from fabloop.cli import bench, campaign, demo, robot, serve, sim, tokens, wafer, worker

app = typer.Typer(
    name="fabloop",
    help="fabloop: HPC-BBO co-design of robot morphology and controller across fabrication cycles.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

serve.register(app)  # serve, db
app.add_typer(tokens.app, name="token")
app.add_typer(campaign.app, name="campaign")
app.add_typer(wafer.app, name="wafer")
app.add_typer(robot.app, name="robot")
worker.register(app)  # worker
demo.register(app)  # demo
app.add_typer(
    sim.app, name="sim", help="Simulated hexapod: evaluate a (morphology, controller), render a gait."
)
app.add_typer(bench.app, name="bench", help="Benchmarks that print figures (--json for scripts).")


def main() -> None:
    """Console-script entry point."""
    app()
