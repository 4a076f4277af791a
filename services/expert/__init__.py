"""The expert service's one code path; ``services.far_expert`` and
``services.near_expert`` are its two configurations."""
