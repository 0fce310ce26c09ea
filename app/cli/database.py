"""The service's settings and database as a command sees them: ``SEMMAP_*`` with the command's flags on top."""

from __future__ import annotations

import argparse
from typing import Any


def settings_from(args: argparse.Namespace) -> Any:
    """``app.settings.Settings`` from the environment, overridden by the flags this command has and was given
    (``--host``, ``--port``, ``--database-url``, ``--detector``, ``--allow-dev-mode``)."""
    from app.settings import Settings

    overrides = {
        k: v
        for k, v in {
            "host": getattr(args, "host", None),
            "port": getattr(args, "port", None),
            "database_url": getattr(args, "database_url", None),
            "detector": getattr(args, "detector", None),
            "allow_dev_mode": getattr(args, "allow_dev_mode", None) or None,
        }.items()
        if v is not None
    }
    return Settings(**overrides)


def sessions(args: argparse.Namespace) -> Any:
    """A session factory on the command's database, migrated to the current schema first."""
    from app.db.core import make_engine, prepare, session_factory

    engine = make_engine(settings_from(args).database_url)
    prepare(engine)
    return session_factory(engine)
