"""semmap's application layer: the command line now; the FastAPI service, database and viewers next."""
