"""The evaluator: the learner's policy on the held-out starts while a run goes on."""
