"""Helpers shared by the tests: running the CLI, the demo processes, files to feed them."""
