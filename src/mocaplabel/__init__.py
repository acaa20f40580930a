"""mocaplabel: online labeling of optical motion-capture markers for several interacting people."""

__version__ = "0.1.0"
