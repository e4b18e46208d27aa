"""What the import contracts (pyproject.toml, `lint-imports`) cannot see: the kind list is complete, and the CLI
starts without the heavy libraries its lazy imports are there to keep out."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import app.jobs.kinds as kinds
from app.jobs.registry import JobKind

ROOT = Path(__file__).resolve().parents[2]


def test_every_job_kind_defined_is_in_the_one_list() -> None:
    defined = {}
    for info in pkgutil.iter_modules(kinds.__path__):
        module = importlib.import_module(f"{kinds.__name__}.{info.name}")
        defined.update({f"{info.name}.{name}": obj for name, obj in vars(module).items() if isinstance(obj, JobKind)})
    assert defined, "no JobKind constants found"
    missing = [name for name, kind in defined.items() if kind not in kinds.KINDS]
    assert missing == [], f"JobKind constants not listed in app.jobs.kinds.KINDS: {missing}"
    assert [k.name for k in kinds.all_kinds()] == sorted(k.name for k in kinds.KINDS)


def test_the_cli_starts_without_the_heavy_libraries() -> None:
    heavy = ("torch", "transformers", "huey", "redis", "uvicorn", "fastapi", "zarr", "gymnasium", "matplotlib")
    code = ("import sys, app.cli\n"
            f"print(','.join(m for m in {heavy!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         check=True)
    assert out.stdout.strip() == "", f"`dasip` imports {out.stdout.strip()} at start-up"
