"""`kinfuse fuse` (work in progress)."""

import typer


def register(app: typer.Typer) -> None:
    @app.command("fuse")
    def _cmd():
        """Not available yet."""
        raise typer.Exit(1)
