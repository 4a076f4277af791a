"""Landings through the real stack: the harness, the paper's trials, one landing, replays, rendered descents."""
