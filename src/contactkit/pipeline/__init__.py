"""Pipeline: raw-log sources, sync, labelers, stages and the runner that owns
execution (local process pool or Ray), commits, retries, progress and
quarantine. See docs/raw-format.md and docs/data-layout.md."""
