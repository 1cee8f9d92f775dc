"""Request and response bodies of the API (pydantic only: services import them too)."""
