"""The exotune server: FastAPI app, database, jobs (ARCHITECTURE 4).

Dependency direction: ``cli → server → core``; the server calls the core and
reimplements none of it.
"""
