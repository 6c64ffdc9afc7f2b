"""Metrics shared by every stage (clouds, registration, ...), measured against ground truth."""
