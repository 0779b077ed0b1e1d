"""The processes of the pipeline, one folder each, and the `hgcr` command line."""
