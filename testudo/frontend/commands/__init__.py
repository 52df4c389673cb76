"""The subcommands of `testudo`, one module per job."""
