"""Scene builders: procedural scenes written as .blend files (tests, demo, templates)."""
