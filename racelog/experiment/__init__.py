"""Experiments: what one run does (protocols) and the whole study as jobs."""
