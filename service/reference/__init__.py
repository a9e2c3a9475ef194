"""Slow, obviously-correct reference implementations.

Tests and benchmarks compare the vectorised runtime ops with these on random inputs. They are
written for clarity (Python loops, shapely, exact algorithms), never for serving; shapely comes
with the ``dev`` extra and is imported inside the functions that need it.
"""
