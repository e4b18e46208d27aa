"""Statements compiled once per dialect and run on the driver's own cursor, inside the session's transaction.

On the labelling hot path (next, vote) SQLAlchemy's execution layer (the compiled-cache lookup, the execution
context, events, result wrapping) costs several times what SQLite spends running each statement. `Prepared`
keeps what that layer would work out on every call (the SQL text for the dialect, the order of the parameters,
the bind and result converters of the column types, the values of literal binds such as LIMIT 1) and hands the
driver the text and the converted values directly. The statement is still built with SQLAlchemy Core, so the
SQL is the same on SQLite and PostgreSQL; only the per-call work goes.

    _MY_LEASES = Prepared(select(...).where(lease.c.user_id == bindparam("user")))
    rows = _MY_LEASES.run(session, {"user": 7}).all()

Expanding binds (`IN (bindparam(..., expanding=True))`) take a non-empty list; each list length gets its own
text. An INSERT is compiled for the keys of its parameters: give every column a value (as the Core statements
on the hot path do), since no Python-side column default is applied here.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy.engine import Dialect
from sqlalchemy.exc import DBAPIError
from sqlalchemy.sql import ClauseElement
from sqlmodel import Session

Converter = Callable[[Any], Any] | None


@dataclass(frozen=True)
class _Bind:
    name: str  # the rendered name
    key: str  # the caller's parameter key
    default: Any  # a literal bind's value (LIMIT 1); None where the caller must give it
    required: bool
    expanding: bool
    convert: Converter


@dataclass
class _Plan:
    sql: str
    positional: bool
    order: tuple[str, ...]  # rendered names in text order (positional paramstyles)
    binds: dict[str, _Bind]  # by rendered name
    columns: tuple[Any, ...]  # the selected columns (SQL types), converters made from them at the first run
    results: tuple[Converter, ...] | None  # () where no column needs one
    texts: dict[tuple[int, ...], str]  # the text for each combination of expanding list lengths


class Rows:
    """The few result methods the hot path uses (all rows are fetched at once)."""

    __slots__ = ("rowcount", "rows")

    def __init__(self, rows: list[tuple], rowcount: int) -> None:
        self.rows = rows
        self.rowcount = rowcount

    def all(self) -> list[tuple]:
        return self.rows

    def first(self) -> tuple | None:
        return self.rows[0] if self.rows else None

    def scalar(self) -> Any:
        return self.rows[0][0] if self.rows else None

    def one(self) -> tuple:
        if len(self.rows) != 1:
            raise LookupError(f"expected one row, got {len(self.rows)}")
        return self.rows[0]

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.rows)


def _converter(type_: Any, dialect: Dialect, kind: str, coltype: Any = None) -> Converter:
    impl = type_.dialect_impl(dialect)
    return impl.bind_processor(dialect) if kind == "bind" else impl.result_processor(dialect, coltype)


class Prepared:
    """A Core statement, compiled for each dialect (and INSERT key set) on first use."""

    def __init__(self, stmt: ClauseElement) -> None:
        self.stmt = stmt
        self._plans: dict[tuple, _Plan] = {}
        self._lock = threading.Lock()

    def _plan(self, dialect: Dialect, params: Mapping[str, Any]) -> _Plan:
        is_insert = getattr(self.stmt, "is_insert", False)
        key = (dialect.name, dialect.driver, frozenset(params) if is_insert else None)
        plan = self._plans.get(key)
        if plan is None:
            with self._lock:
                plan = self._plans.get(key) or self._compile(dialect, sorted(params) if is_insert else None)
                self._plans[key] = plan
        return plan

    def _compile(self, dialect: Dialect, column_keys: list[str] | None) -> _Plan:
        compiled = self.stmt.compile(dialect=dialect, column_keys=column_keys)
        if column_keys is not None:
            # a column with a Python-side default that the caller left out: SQLAlchemy would fill it in, we do not
            missing = sorted(bp.key for bp in compiled.bind_names if bp.key not in column_keys)
            if missing:
                raise ValueError(f"give every column of the INSERT a value; missing: {', '.join(missing)}")
        binds: dict[str, _Bind] = {}
        for bp, name in compiled.bind_names.items():
            literal = not bp.required and bp.callable is None
            binds[name] = _Bind(name, bp.key, bp.value if literal else None, not literal, bool(bp.expanding),
                                _converter(bp.type, dialect, "bind"))
        columns = tuple(getattr(self.stmt, "selected_columns", None) or ())
        positional = compiled.positiontup is not None
        return _Plan(compiled.string, positional, tuple(compiled.positiontup or ()), binds, columns, None, {})

    def _text(self, plan: _Plan, lengths: tuple[int, ...], expanding: list[_Bind]) -> str:
        text = plan.texts.get(lengths)
        if text is None:
            text = plan.sql
            for bind, n in zip(expanding, lengths, strict=True):
                marks = (["?"] * n if plan.positional else [f"%({bind.name}_{i})s" for i in range(1, n + 1)])
                text = text.replace(f"__[POSTCOMPILE_{bind.name}]", ", ".join(marks))
            plan.texts[lengths] = text
        return text

    def run(self, session: Session, params: Mapping[str, Any] | None = None) -> Rows:
        """Run inside the session's transaction (begun here if it has not begun) and fetch every row."""
        params = params or {}
        conn = session.connection()
        plan = self._plan(conn.dialect, params)
        values: dict[str, Any] = {}
        expanding: list[_Bind] = []
        for name, bind in plan.binds.items():
            value = params.get(bind.key, bind.default)
            if value is None and bind.required and bind.key not in params:
                raise KeyError(f"a value is required for the bind parameter {bind.key!r}")
            if bind.expanding:
                if not value:
                    raise ValueError(f"{bind.key!r}: an expanding bind needs a non-empty list")
                value = [bind.convert(v) for v in value] if bind.convert else list(value)
                expanding.append(bind)
            elif bind.convert is not None:
                value = bind.convert(value)
            values[name] = value
        text = self._text(plan, tuple(len(values[b.name]) for b in expanding), expanding) if expanding else plan.sql
        args: Sequence[Any] | dict[str, Any]
        if plan.positional:
            args = []
            for name in plan.order:
                value = values[name]
                if plan.binds[name].expanding:
                    args.extend(value)
                else:
                    args.append(value)
        else:
            args = values
            for bind in expanding:
                args.update({f"{bind.name}_{i}": v for i, v in enumerate(args.pop(bind.name), 1)})
        driver = conn.connection.driver_connection
        cursor = driver.cursor()
        try:
            cursor.execute(text, args)
            description = cursor.description  # psycopg builds it on each access
            rows = cursor.fetchall() if description is not None else []
            rowcount = cursor.rowcount
            if plan.results is None and description is not None:
                # some converters depend on the driver's type code of the column (psycopg's numerics)
                converters = tuple(_converter(c.type, conn.dialect, "result", d[1])
                                   for c, d in zip(plan.columns, description, strict=False))
                plan.results = converters if any(converters) else ()
        except conn.dialect.loaded_dbapi.Error as exc:
            # The errors SQLAlchemy would raise (IntegrityError, OperationalError, ...), so that callers and
            # Database.run_write's retries see the same exceptions on both paths.
            gone = conn.dialect.is_disconnect(exc, driver, cursor)
            if gone:
                conn.invalidate(exc)
            raise DBAPIError.instance(text, args, exc, conn.dialect.loaded_dbapi.Error,
                                      connection_invalidated=gone, dialect=conn.dialect) from exc
        finally:
            cursor.close()
        if plan.results:
            rows = [tuple(f(v) if f else v for f, v in zip(plan.results, row, strict=True)) for row in rows]
        return Rows(rows, rowcount)
