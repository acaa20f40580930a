"""Benchmarks of mocaplabel: run them all with ``python -m bench`` (``make bench``)."""
