"""Built-in job kinds; importing this package registers them (app.jobs.registry loads it on first use).

Later kinds (policy-train, rollout, calibrate) live in their own module here or elsewhere and call
``app.jobs.registry.register_kind`` at import; add the import below so workers and the web app know them.
"""

# Each module registers its kinds at import: classifiers (train-cnn, train-resnet18, fewshot-vlm, lora-vlm),
# policy (policy-train), rollout (rollout, calibrate), imports (import: uploads imported in the background).
from app.jobs.kinds import classifiers, imports, policy, rollout  # noqa: F401
