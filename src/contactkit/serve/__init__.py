"""Serving: export, registry, inference service and robot-side runtime. Runs
with the core install plus the ``serve`` extra."""
