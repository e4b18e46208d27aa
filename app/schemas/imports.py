"""Imports: a project's imported datasets, an import's outcome, an import queued as a job."""

from __future__ import annotations

from pydantic import Field

from app.schemas.common import Public, Timestamp
from app.schemas.jobs import JobPublic


class DatasetPublic(Public):
    id: int
    name: str
    format: str = Field(description="the source format (zarr, lerobot, robomimic, video, imagefolder)")
    every: int
    adaptive: bool
    episodes: int
    frames: int
    created_at: Timestamp


class ImportPublic(Public):
    project: str
    dataset_id: int
    name: str
    source_format: str
    episodes: int
    frames: int
    new_images: int = Field(description="images the frame store did not hold yet")


class ImportQueued(Public):
    """`background=true`: the upload is saved and checked; an `import` job does the rest."""

    job: JobPublic
    url: str = Field(description="the job's page")
    file: str = Field(description="the uploaded file's name")
