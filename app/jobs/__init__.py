"""Background jobs (huey dispatch, the app database as the source of truth) and the artifact registry.

    from app.jobs.service import submit_job, cancel_job, get_job, list_jobs, reap
    from app.jobs.worker import Worker, Reaper, run_worker
    from app.jobs.executor import execute_job          # one attempt: claim, run, publish, record
    from app.jobs.registry import JobKind, Param, Prepared, register_kind   # new kinds
    from app.jobs import artifacts                     # list_artifacts, get_artifact, zip_to, export_artifact

docs/jobs.md describes the design, the kinds and how to run workers on other machines.
"""
