"""Evaluation protocols and their metrics (numpy only; torch stays in learning/)."""
