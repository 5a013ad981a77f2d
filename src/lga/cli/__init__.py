"""The `lga` command line, one module per verb family; `lga.cli.main.main` is the entry point."""
