"""Exports: datasets built from labels plus the source, never calling the VLM."""
