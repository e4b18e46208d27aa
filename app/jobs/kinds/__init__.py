"""Built-in job kinds; importing this package registers them (app.jobs.registry loads it on first use).

Later kinds (policy-train, rollout, calibrate) live in their own module here or elsewhere and call
``app.jobs.registry.register_kind`` at import; add the import below so workers and the web app know them.
"""

from app.jobs.kinds import classifiers  # noqa: F401  (registers train-cnn, train-resnet18, fewshot-vlm, lora-vlm)
