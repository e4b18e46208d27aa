"""DB models (SQLModel). Importing this package registers every table on `SQLModel.metadata`.

One module per resource; later issues add theirs (e.g. app/models/job.py) and import it here.
"""

from __future__ import annotations

from sqlmodel import SQLModel

from app.models.artifact import Artifact
from app.models.base import NAMING_CONVENTION, utcnow
from app.models.frame import Frame, FrameSlot
from app.models.job import Job, JobLog, JobStatus, JobWorker
from app.models.project import Dataset, Episode, Project
from app.models.snapshot import Snapshot, SnapshotRow
from app.models.suggestion import QueueOrder, Suggester, Suggestion, SuggestionDisplay, SuggestionSource
from app.models.user import ROLE_RANK, ApiToken, AuthSession, LoginFailure, Role, User
from app.models.vote import (
    UNSURE,
    Consensus,
    ConsensusMethod,
    ConsensusStatus,
    FrameAction,
    FrameReview,
    GoldLabel,
    Lease,
    Skip,
    Vote,
    VoteEvent,
    VoteMode,
)

metadata = SQLModel.metadata

__all__ = [
    "NAMING_CONVENTION",
    "ROLE_RANK",
    "UNSURE",
    "ApiToken",
    "Artifact",
    "AuthSession",
    "Consensus",
    "ConsensusMethod",
    "ConsensusStatus",
    "Dataset",
    "Episode",
    "Frame",
    "FrameAction",
    "FrameReview",
    "FrameSlot",
    "GoldLabel",
    "Job",
    "JobLog",
    "JobStatus",
    "JobWorker",
    "Lease",
    "LoginFailure",
    "Project",
    "QueueOrder",
    "Role",
    "Skip",
    "Snapshot",
    "SnapshotRow",
    "Suggester",
    "Suggestion",
    "SuggestionDisplay",
    "SuggestionSource",
    "User",
    "Vote",
    "VoteEvent",
    "VoteMode",
    "metadata",
    "utcnow",
]
