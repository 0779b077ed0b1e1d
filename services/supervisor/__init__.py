"""`hgcr up`: the whole system on one machine, planned from compose.yaml."""
