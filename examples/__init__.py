"""Runnable examples; see each module's docstring (run them from the repository root)."""
