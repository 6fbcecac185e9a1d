"""`kinfuse inspect` (work in progress)."""

import typer


def register(app: typer.Typer) -> None:
    @app.command("inspect")
    def _cmd():
        """Not available yet."""
        raise typer.Exit(1)
