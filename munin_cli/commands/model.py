"""``munin model show`` and ``munin model plot``."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    model_app = typer.Typer(help="Inspect the device model (kinematics, Jacobians, mass matrix).", no_args_is_help=True)
    app.add_typer(model_app, name="model")

    @model_app.command("show")
    def show() -> None:
        """Placeholder: filled in by the model command work."""
        raise typer.Exit(0)
