"""The `octodiff` command line."""
