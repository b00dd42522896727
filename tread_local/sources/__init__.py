"""Adapters that turn a source dataset on disk into tread_local.episodes.Episode records."""
