"""Background jobs: huey dispatch, with the app database as the source of truth.

    from app.jobs.submit import submit_job                      # check params, insert, enqueue
    from app.jobs.service import cancel_job, get_job, list_jobs, reap
    from app.jobs.worker import Worker, Reaper, run_worker
    from app.jobs.executor import execute_job                   # one attempt: claim, run, publish, record
    from app.jobs.registry import JobKind, Param, Prepared      # what a kind is made of
    from app.jobs.kinds import KINDS, get_kind, all_kinds       # the kinds, one explicit list

The registries the jobs publish into (artifacts, policies, rollout results) are services: app.services.artifacts,
app.services.policies, app.services.rollouts. docs/jobs.md describes the design, the kinds and how to run
workers on other machines.
"""
