"""The command line: typer app, one module per subcommand; nothing else prints or exits."""
