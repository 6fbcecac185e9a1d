from kinfuse.cli.app import main

main()
