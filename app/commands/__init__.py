"""`veriros` subcommands beyond the core ones in app/cli.py, one module per command group.

Each module has `register(subparsers)`; app/cli.py calls it while building the parser.
"""
