"""The studio's business logic. Routes, CLI commands and jobs call these; they raise `ServiceError`s."""
