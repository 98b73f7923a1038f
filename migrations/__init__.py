"""Alembic migrations of the parcal schema (the only way it is created or changed)."""
