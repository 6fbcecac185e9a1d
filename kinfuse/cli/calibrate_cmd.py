"""`kinfuse calibrate` (work in progress)."""

import typer


def register(app: typer.Typer) -> None:
    @app.command("calibrate")
    def _cmd():
        """Not available yet."""
        raise typer.Exit(1)
