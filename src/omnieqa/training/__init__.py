"""Fine-tuning BLIP-2 ITM for question-conditioned relevance: VQAv2 pairs, the question filter, the supervised
contrastive ITM loss, the LoRA placement and the resumable trainer."""

from .._exports import lazy_getattr

_WHERE = {
    "supcon_itm_loss": ".loss", "positives": ".loss",
    "QFORMER_LORA_TARGETS": ".lora", "lora_config": ".lora",
    "Example": ".trainer", "TrainConfig": ".trainer", "Trainer": ".trainer", "cosine_with_warmup": ".trainer",
    "epoch_order": ".trainer", "split_by_image": ".trainer", "validation_counts": ".trainer",
    "DatasetError": ".vqav2", "Pair": ".vqav2", "load_pairs": ".vqav2",
    "apply_verified": ".question_filter", "classify": ".question_filter", "read_verified": ".question_filter",
    "write_generic": ".question_filter",
}
__all__ = sorted(_WHERE)
__getattr__ = lazy_getattr(__name__, _WHERE)
