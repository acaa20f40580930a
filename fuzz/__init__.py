"""Coverage-guided fuzzing of mocaplabel's decoders and ingest path (see fuzz/README.md)."""
