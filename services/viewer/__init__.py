"""Live viewer in the browser: camera with both experts' boxes, choice, phase, plots, path (see README.md)."""
