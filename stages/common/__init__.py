"""Pieces that every stage may import: artifacts, geometry, frames, datasets, errors, progress, devices."""
