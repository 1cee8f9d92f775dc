"""API tests (a package, so its helpers do not clash with tests/factories.py)."""
