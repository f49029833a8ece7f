"""Scoring of reconstructions and generations against a preprocessed dataset."""
