"""The paper's LoRA placement on BLIP-2: every Q-Former attention (self and cross: query, key, value, output) and
feed-forward linear, the `_query` variants that the 32 learned queries use included; the ITM head trained fully;
the vision encoder and query tokens frozen."""

from __future__ import annotations

# peft full-matches a string target against module names.
QFORMER_LORA_TARGETS = (
    r"(?:.*\.)?qformer\.encoder\.layer\.\d+\."
    r"(?:(?:attention|crossattention)\.(?:attention\.(?:query|key|value)|output\.dense)"
    r"|(?:intermediate|output|intermediate_query|output_query)\.dense)"
)


def lora_config(r: int = 16, alpha: int = 32, dropout: float = 0.0):
    """peft LoraConfig of the paper (r 16, alpha 32) with the ITM head in modules_to_save."""
    from peft import LoraConfig

    return LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=QFORMER_LORA_TARGETS,
                      modules_to_save=["itm_head"], bias="none")
