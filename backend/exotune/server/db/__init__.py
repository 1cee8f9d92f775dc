"""Database: declarative base, engine factory, models, migrations."""
