"""The far-range expert (see services.expert.node)."""
