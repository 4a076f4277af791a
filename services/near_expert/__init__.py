"""The near-range expert (see services.expert.node)."""
