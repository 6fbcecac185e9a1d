"""The kinfuse command (typer): app (the entry point), one module per subcommand, signals, paths
(the outputs' checks), console."""
