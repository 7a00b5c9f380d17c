"""Datasets: episode store access, dataset kinds (schemas), the deterministic
webdataset shard writer, manifest, stats, splits and torch IterableDatasets.
No Lightning here."""
