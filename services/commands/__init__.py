"""One-shot jobs of the `hgcr` command line: training, demonstrations, log tools, replay."""
