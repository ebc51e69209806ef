"""One module per `kama` sub-command: add_parser(subparsers) registers it, its func runs it."""
