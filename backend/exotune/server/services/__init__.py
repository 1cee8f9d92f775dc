"""Use cases of the server: no FastAPI imports; they flush, raise AppError, never commit."""
