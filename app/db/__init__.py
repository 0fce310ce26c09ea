"""The landmark database (SQLAlchemy 2 + Alembic)."""
