"""Synthetic scenes and cameras, recordings, and real data sets on disk, as feeds."""
