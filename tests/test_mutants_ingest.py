"""ingest: the behaviours the broader tests let through."""
