"""Uniform sequences exact to their published definitions (placeholder until the generators land)."""
