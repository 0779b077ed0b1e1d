"""The learner service: ingests transitions from every source, runs HGCR-DDPG, publishes weights."""
