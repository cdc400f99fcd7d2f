"""racelog: run, record, query and replay learning experiments on the Racetrack benchmark."""

__version__ = "0.1.0"
