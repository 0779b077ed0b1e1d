"""The paper's experiments: grid files, the resumable runner, the report."""
