"""Fine-tuning BLIP-2 ITM for question-conditioned relevance."""
