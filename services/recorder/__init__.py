"""The recorder service: every sample of a run, byte for byte, into rotating MCAP files."""
