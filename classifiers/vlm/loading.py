"""Finding, checking and loading a Qwen2.5-VL model folder (or a hub id where the user has network).

The model source is, in order: the ``model_path`` argument, else ``DASIP_VLM_PATH``. A local folder is checked
before anything heavy is loaded, so a wrong folder gives one :class:`VLMError` naming what is missing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

from classifiers.vlm.errors import VLMError
from classifiers.vlm.params import DEFAULT_IMAGE_SIZE, Precision, Quantization

log = logging.getLogger(__name__)

ENV_VAR = "DASIP_VLM_PATH"
# Architectures whose processor, chat template and generation interface this package uses.
SUPPORTED_MODEL_TYPES = ("qwen2_5_vl", "qwen2_vl")
QUANTIZATIONS: tuple[str, ...] = get_args(Quantization)
PRECISIONS: tuple[str, ...] = get_args(Precision)

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_WEIGHT_FILES = (
    "model.safetensors",
    "model.safetensors.index.json",
    "pytorch_model.bin",
    "pytorch_model.bin.index.json",
)
_TOKENIZER_FILES = ("tokenizer.json", "vocab.json")
_IMAGE_PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")


@dataclass(frozen=True)
class ModelRef:
    """What an artifact records about its base model: where it was and a hash of its config."""

    path: str
    config_hash: str
    model_type: str

    def to_dict(self) -> dict[str, str]:
        return {"path": self.path, "config_hash": self.config_hash, "model_type": self.model_type}


def resolve_source(model_path: str | os.PathLike[str] | None) -> str:
    """The model folder (absolute) or hub id to load; VLMError when none is given or it is not there."""
    src = str(model_path) if model_path is not None else os.environ.get(ENV_VAR, "")
    if not src:
        raise VLMError(f"no VLM model given: pass a model folder or set {ENV_VAR} to a local Hugging Face folder")
    path = Path(src).expanduser()
    if path.exists():
        if not path.is_dir():
            raise VLMError(f"{path}: the VLM model source must be a folder, not a file")
        return str(path.resolve())
    offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0") or os.environ.get(
        "TRANSFORMERS_OFFLINE", ""
    ) not in ("", "0")
    if _HUB_ID.match(src) and not src.startswith((".", "/", "~")) and not offline:
        return src  # a hub id: from_pretrained downloads it (the user has network)
    raise VLMError(
        f"{src}: VLM model folder does not exist"
        + (" (hub ids are refused while HF_HUB_OFFLINE is set)" if _HUB_ID.match(src) and offline else "")
    )


def _read_config(src: str) -> tuple[dict[str, Any], str]:
    if Path(src).is_dir():
        cfg_path = Path(src) / "config.json"
        if not cfg_path.is_file():
            raise VLMError(f"{src}: no config.json (not a Hugging Face model folder)")
    else:
        from transformers.utils import cached_file

        try:
            cfg_path = Path(cached_file(src, "config.json"))
        except OSError as exc:
            raise VLMError(f"{src}: could not fetch config.json from the hub ({exc})") from None
    try:
        config = json.loads(cfg_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise VLMError(f"{cfg_path}: config.json is not valid JSON ({exc})") from None
    if not isinstance(config, dict):
        raise VLMError(f"{cfg_path}: config.json is not a JSON object")
    return config, str(cfg_path)


def config_hash(config: dict[str, Any]) -> str:
    """sha256 of the config's canonical JSON: the same model folder gives the same hash on any machine."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def check_model_source(model_path: str | os.PathLike[str] | None) -> ModelRef:
    """Check that the source is a loadable Qwen2.5-VL-compatible model; VLMError naming what is missing."""
    src = resolve_source(model_path)
    config, cfg_path = _read_config(src)
    model_type = config.get("model_type")
    if model_type not in SUPPORTED_MODEL_TYPES:
        archs = config.get("architectures")
        raise VLMError(
            f"{cfg_path}: model_type {model_type!r} (architectures {archs}) is not a Qwen2.5-VL-compatible "
            f"vision-language model (supported: {', '.join(SUPPORTED_MODEL_TYPES)})"
        )
    if Path(src).is_dir():
        folder = Path(src)
        names = {p.name for p in folder.iterdir()}
        if not any(f in names for f in _WEIGHT_FILES):
            raise VLMError(f"{folder}: no model weights (expected one of {', '.join(_WEIGHT_FILES)})")
        if not any(f in names for f in _TOKENIZER_FILES):
            raise VLMError(f"{folder}: no tokenizer files (expected tokenizer.json or vocab.json + merges.txt)")
        if not any(f in names for f in _IMAGE_PROCESSOR_FILES):
            raise VLMError(
                f"{folder}: no image processor config (expected preprocessor_config.json or processor_config.json)"
            )
        if not _has_chat_template(folder, names):
            raise VLMError(f"{folder}: no chat template (chat_template.jinja/.json or in tokenizer_config.json)")
    return ModelRef(path=src, config_hash=config_hash(config), model_type=str(model_type))


def _has_chat_template(folder: Path, names: set[str]) -> bool:
    if names & {"chat_template.jinja", "chat_template.json"}:
        return True
    for name in ("tokenizer_config.json", "processor_config.json"):
        if name in names:
            try:
                if json.loads((folder / name).read_text()).get("chat_template"):
                    return True
            except (OSError, ValueError, AttributeError):
                continue
    return False


def _quiet_transformers() -> None:
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()


def load_processor(src: str, image_size: int = DEFAULT_IMAGE_SIZE):
    """AutoProcessor with its pixel budget capped at image_size x image_size and left padding."""
    from transformers import AutoProcessor

    _quiet_transformers()
    try:
        processor = AutoProcessor.from_pretrained(src)
    except Exception as exc:  # transformers raises OSError/ValueError/KeyError for broken folders
        raise VLMError(f"{src}: could not load the processor ({type(exc).__name__}: {exc})") from None
    if not hasattr(processor, "image_processor") or not hasattr(processor, "tokenizer"):
        raise VLMError(f"{src}: the processor has no image processor or tokenizer (not a vision-language model)")
    cap_pixels(processor.image_processor, image_size * image_size)
    # Left padding keeps every prompt's answer position at the last column of a batch.
    processor.tokenizer.padding_side = "left"
    if processor.tokenizer.pad_token is None:
        processor.tokenizer.pad_token = processor.tokenizer.eos_token
    return processor


def pixel_budget(image_processor) -> tuple[int, int]:
    """(min_pixels, max_pixels) of a Qwen2-VL image processor (transformers 5 keeps them in ``size``)."""
    size = getattr(image_processor, "size", None) or {}
    get = size.get if hasattr(size, "get") else (lambda k, d=None: getattr(size, k, d))
    lo = get("shortest_edge") or getattr(image_processor, "min_pixels", None)
    hi = get("longest_edge") or getattr(image_processor, "max_pixels", None)
    if lo is None or hi is None:
        raise VLMError(f"image processor {type(image_processor).__name__} has no pixel budget (min/max pixels)")
    return int(lo), int(hi)


def cap_pixels(image_processor, max_pixels: int) -> tuple[int, int]:
    """Lower the processor's max pixels to ``max_pixels`` (never raise it); returns the new (min, max)."""
    lo, hi = pixel_budget(image_processor)
    hi = min(hi, max_pixels)
    lo = min(lo, hi)
    image_processor.size = {"shortest_edge": lo, "longest_edge": hi}
    for name, value in (("min_pixels", lo), ("max_pixels", hi)):
        if hasattr(image_processor, name):
            setattr(image_processor, name, value)
    return lo, hi


def label_token_ids(tokenizer, classes: Sequence[str]) -> list[int]:
    """The token id of each label; VLMError when a label is not exactly one token or two labels share one."""
    ids: list[int] = []
    for label in classes:
        toks = tokenizer.encode(label, add_special_tokens=False)
        if len(toks) != 1:
            pieces = tokenizer.convert_ids_to_tokens(toks)
            raise VLMError(
                f"label {label!r} is {len(toks)} tokens {pieces} in this model's tokenizer; "
                "constrained scoring needs every label to be one token (use single letters)"
            )
        ids.append(int(toks[0]))
    if len(set(ids)) != len(ids):
        raise VLMError(f"labels {list(classes)} do not map to distinct tokens ({ids})")
    return ids


def resolve_device(device: str | None = None) -> str:
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise VLMError(f"device {device!r} asked for, but CUDA is not available on this machine")
    return device


def resolve_precision(precision: str, device: str):
    """torch dtype for the base weights: fp32 on CPU, bf16 (or fp16 where bf16 is missing) on GPU."""
    import torch

    if precision not in PRECISIONS:
        raise VLMError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        if not device.startswith("cuda"):
            return torch.float32
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}[precision]


def resolve_quantization(quantization: str | None, device: str) -> str:
    """The quantization that will really be used: bitsandbytes only on CUDA (it also 'works' on CPU: gate it)."""
    q = quantization or "none"
    if q not in QUANTIZATIONS:
        raise VLMError(f"quantization {q!r} is not one of {', '.join(QUANTIZATIONS)}")
    if q != "none" and not device.startswith("cuda"):
        log.warning("quantization %s needs CUDA; running unquantised on %s", q, device)
        return "none"
    if q != "none":
        try:
            import bitsandbytes  # noqa: F401
        except ImportError:
            raise VLMError(
                f"quantization {q!r} needs bitsandbytes: pip install 'dasip-studio[gpu]'"
            ) from None
    return q


def _quantization_config(quantization: str, dtype):
    from transformers import BitsAndBytesConfig

    # The vision merger and the LM head stay in full precision: small, and quantizing them costs accuracy.
    skip = ["lm_head", "merger"]
    if quantization == "8bit":
        return BitsAndBytesConfig(load_in_8bit=True, llm_int8_skip_modules=skip)
    return BitsAndBytesConfig(
        load_in_4bit=True,
        bnb_4bit_quant_type="nf4",
        bnb_4bit_compute_dtype=dtype,
        bnb_4bit_use_double_quant=True,
        llm_int8_skip_modules=skip,
    )


@dataclass
class LoadedVLM:
    """A model, its processor and where they came from. ``model`` may be a peft model."""

    model: Any
    processor: Any
    ref: ModelRef
    device: str
    dtype: Any
    quantization: str = "none"
    image_size: int = DEFAULT_IMAGE_SIZE


def load_vlm(
    model_path: str | os.PathLike[str] | None = None,
    *,
    device: str | None = None,
    precision: str = "auto",
    quantization: str | None = None,
    image_size: int = DEFAULT_IMAGE_SIZE,
    device_map: Any = None,
) -> LoadedVLM:
    """Check and load a model folder with the real ``from_pretrained`` code (in eval mode)."""
    import torch
    from transformers import AutoModelForImageTextToText

    ref = check_model_source(model_path)
    dev = resolve_device(device)
    dtype = resolve_precision(precision, dev)
    quant = resolve_quantization(quantization, dev)
    processor = load_processor(ref.path, image_size=image_size)
    _quiet_transformers()
    kwargs: dict[str, Any] = {"dtype": dtype}
    if quant != "none":
        kwargs["quantization_config"] = _quantization_config(quant, dtype)
        kwargs["device_map"] = device_map if device_map is not None else {"": torch.cuda.current_device()}
    try:
        model = AutoModelForImageTextToText.from_pretrained(ref.path, **kwargs)
    except Exception as exc:
        raise VLMError(f"{ref.path}: could not load the model ({type(exc).__name__}: {exc})") from None
    if quant == "none":
        model.to(dev)
    model.eval()
    return LoadedVLM(model=model, processor=processor, ref=ref, device=dev, dtype=dtype, quantization=quant,
                     image_size=image_size)
