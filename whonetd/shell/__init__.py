"""The shell: moves data in and out (logs, live bus, GNSS sources, socket, state)."""
