"""MCAP recorder: every message of a namespace, as Foxglove channels and raw (see README.md)."""
