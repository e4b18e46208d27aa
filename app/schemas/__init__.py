"""What the JSON API answers: one pydantic model per answer, one module per resource.

Routes declare these as `response_model=` (FastAPI validates every answer against it and the OpenAPI schema
documents it); `common.errors(...)` declares the statuses a route can refuse with, all with the one error body
`ErrorOut` (`{"detail": str}`). Names follow one pattern: `XPublic` is what a client sees of a resource X,
further models name the answer of one action (`VotePublic`, `TimelineResult`). The services build plain dicts
and rows; a model either reads a row (`UserPublic.of`) or validates the service's dict.

`Public` forbids undeclared keys, so a field a service adds without declaring it fails the tests (a 500)
instead of being dropped silently.
"""
