"""Entry points: replay and the daemon, the command lines."""
