"""The cageverify unit and integration tests (run: python -m pytest tests)."""
