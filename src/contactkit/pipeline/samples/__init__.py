"""Sample builders: what the ``samples`` stage runs to turn one ingested episode (and its labels) into
samples of a dataset kind. One module per kind, registered in :data:`contactkit.catalog.SAMPLE_BUILDERS`;
the kind itself (its fields) is declared in ``contactkit.datasets``."""
