"""OpenEQA evaluation: the question set, resumable runs, the LLM-Match judge, and the paper's tables."""
