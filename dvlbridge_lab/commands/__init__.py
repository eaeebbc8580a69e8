"""Lab subcommands of the ``dvlbridge`` command line, one module each."""
