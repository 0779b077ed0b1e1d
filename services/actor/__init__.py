"""The actor service: a cloth env driven by the current policy, publishing every transition."""
