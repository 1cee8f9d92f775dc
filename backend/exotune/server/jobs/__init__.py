"""Tuning jobs: the queue Protocol, its local implementation and the one job function."""
