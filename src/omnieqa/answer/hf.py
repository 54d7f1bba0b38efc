"""`hf:<source>` (`local:<folder>` or a hub id): a transformers image-text-to-text model answering locally
(Qwen2-VL, Qwen2.5-VL first).

The prompt parts become one user turn of the checkpoint's chat template (pictures numbered), the images are not
resized beyond what the model's patching needs unless `min_pixels` / `max_pixels` say so, and decoding is greedy.
On a GPU the model runs in bfloat16; when its weights would fill more than 85% of one GPU it is spread over all
of them (`device_map="auto"`, which needs the `accelerate` package). No torchvision is needed: the stock Qwen2-VL processor insists on a video processor
that requires it, so for Qwen-VL checkpoints the processor is built from the image processor and tokenizer.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch
from PIL import Image

from ..models.base import pick_device
from ..models.hub import fingerprint_of, load_pretrained, weights_bytes
from ..models.spec import Source
from .base import MAX_NEW_TOKENS, SEED, Answer, AnswerError, Part, Prompt, PromptedAnswerer

_QWEN_VL = {"qwen2_vl": "Qwen2VLProcessor", "qwen2_5_vl": "Qwen2_5_VLProcessor"}


def _without_video(processor_class_name: str):
    """The Qwen-VL processor class with its video processor removed (ProcessorMixin reads the parts from the
    signature of __init__, so a signature without it leaves image processor and tokenizer only)."""
    import transformers
    from transformers.processing_utils import ProcessorMixin

    base = getattr(transformers, processor_class_name)

    class ImageOnly(base):
        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            self.image_token = getattr(tokenizer, "image_token", None) or "<|image_pad|>"
            self.video_token = getattr(tokenizer, "video_token", None) or "<|video_pad|>"
            self.image_token_id = tokenizer.convert_tokens_to_ids(self.image_token)
            self.video_token_id = tokenizer.convert_tokens_to_ids(self.video_token)
            ProcessorMixin.__init__(self, image_processor, tokenizer, chat_template=chat_template)

    ImageOnly.__name__ = f"{processor_class_name}ImageOnly"
    return ImageOnly


def load_processor(source: str, model_type: str, min_pixels: int | None = None, max_pixels: int | None = None):
    import transformers

    if model_type in _QWEN_VL:
        tokenizer = load_pretrained(transformers.AutoTokenizer, source)
        image_processor = load_pretrained(transformers.AutoImageProcessor, source)
        if min_pixels or max_pixels:
            size = dict(image_processor.size)
            size.update({k: v for k, v in (("shortest_edge", min_pixels), ("longest_edge", max_pixels)) if v})
            image_processor.size = size
        template = tokenizer.chat_template
        if not template:
            raise AnswerError(f"{source}: the tokenizer has no chat template")
        return _without_video(_QWEN_VL[model_type])(image_processor=image_processor, tokenizer=tokenizer,
                                                    chat_template=template)
    processor = load_pretrained(transformers.AutoProcessor, source)
    if not hasattr(processor, "image_processor"):
        raise AnswerError(f"{source}: no image processor could be loaded for model type {model_type!r}")
    return processor


def _larger_than_one_gpu(source: str, device: torch.device, dtype: torch.dtype) -> bool:
    """Whether the weights (at `dtype`) would take more than 85% of one GPU: then they are spread over all
    GPUs. Unknown sizes count as large only when there are several GPUs to spread over."""
    size = weights_bytes(source)
    if size is None:
        return torch.cuda.device_count() > 1
    # stored sizes are in the checkpoint's dtype; assume 2 bytes a parameter as most VLM checkpoints are stored
    needed = size * torch.finfo(dtype).bits / 16
    return needed > 0.85 * torch.cuda.get_device_properties(device).total_memory


class HFAnswerer(PromptedAnswerer):
    """A local transformers VLM (see the module docstring)."""

    def __init__(self, source: str, prompt: Prompt | None = None, device: str | None = None,
                 dtype: torch.dtype | None = None, min_pixels: int | None = None, max_pixels: int | None = None,
                 device_map: str | None = None):
        import transformers

        super().__init__(prompt)
        self.source = source
        self.spec = f"hf:{Source.loaded(source)}"
        self.key_spec = f"hf:{source}"  # the spelling before sources had prefixes: see `base.spec_for_keys`
        self.device = pick_device(device)
        on_gpu = self.device.type == "cuda"
        self.dtype = dtype or (torch.bfloat16 if on_gpu else torch.float32)
        config = load_pretrained(transformers.AutoConfig, source)
        if device_map is None and on_gpu and _larger_than_one_gpu(source, self.device, self.dtype):
            device_map = "auto"
        kwargs = {"device_map": device_map} if device_map else {}
        model = load_pretrained(transformers.AutoModelForImageTextToText, source, dtype=self.dtype, **kwargs)
        self.model = (model if device_map else model.to(self.device)).eval()
        self.processor = load_processor(source, config.model_type, min_pixels, max_pixels)
        self.fingerprint = fingerprint_of(source, getattr(config, "_commit_hash", None))

    def inputs(self, parts: Sequence[Part]):
        """The processor's model inputs for the prompt parts (one user turn)."""
        content, images = [], []
        for part in parts:
            if isinstance(part, str):
                content.append({"type": "text", "text": part})
            else:
                content.append({"type": "image"})
                images.append(Image.fromarray(np.ascontiguousarray(part)))
        text = self.processor.apply_chat_template([{"role": "user", "content": content}], tokenize=False,
                                                  add_generation_prompt=True, add_vision_id=True)
        return self.processor(text=[text], images=images or None, return_tensors="pt")

    @torch.inference_mode()
    def complete(self, parts: Sequence[Part], max_new_tokens: int = MAX_NEW_TOKENS) -> Answer:
        start = time.perf_counter()
        inputs = self.inputs(parts).to(self.model.device)
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        torch.manual_seed(SEED)
        out = self.model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False)
        prompt_len = inputs["input_ids"].shape[1]
        new = out[0, prompt_len:]
        text = self.processor.batch_decode(new[None], skip_special_tokens=True)[0]
        return Answer(text.strip(), time.perf_counter() - start, int(prompt_len), int(new.numel()))
