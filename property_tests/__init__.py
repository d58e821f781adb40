"""Hypothesis property suites: the empirical check of the cage runtime against its proofs."""
