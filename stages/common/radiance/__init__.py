"""Radiance-field pieces shared by ``fit`` (which trains fields) and ``render`` (which renders them)."""
