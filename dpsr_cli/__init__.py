"""The ``dpsr`` command line: argument parsing, logging, progress and exit codes. No algorithms here."""
