"""A generic, content-addressed, resumable dataflow runner (knows nothing about bodies)."""
