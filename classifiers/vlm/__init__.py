"""Vision-language difficulty classifiers: few-shot Qwen2.5-VL prompting and LoRA fine-tuning.

Importing this package is cheap; torch, transformers and peft are imported by the submodules that need them.
``classifiers.vlm.fewshot`` registers the artifact kind ``fewshot-vlm`` and ``classifiers.vlm.lora`` the kind
``lora-vlm`` with ``classifiers.artifact`` when they are imported.
"""

from classifiers.vlm.errors import Cancelled, EndpointError, VLMError

__all__ = ["Cancelled", "EndpointError", "VLMError"]
