"""OpenEQA evaluation: the question set, resumable runs, the LLM-Match judge, and the paper's tables."""

from .._exports import lazy_getattr

_WHERE = {
    "CATEGORIES": ".openeqa", "SETTINGS": ".openeqa", "Question": ".openeqa", "by_episode": ".openeqa",
    "category_counts": ".openeqa", "load_questions": ".openeqa", "load_setting": ".openeqa",
    "Judgement": ".judge", "LLMMatchJudge": ".judge", "judge_predictions": ".judge", "judge_prompt": ".judge",
    "llm_match": ".judge", "openeqa_truncate": ".judge", "parse_mark": ".judge",
    "PredictionLog": ".runs", "RunSummary": ".runs", "ScoreStore": ".runs",
    "read_predictions": ".runs", "record_key": ".runs", "run_evaluation": ".runs",
    "Results": ".tables", "Table": ".tables", "table2": ".tables", "table3": ".tables", "table4": ".tables",
    "table_s3": ".tables", "table_s4": ".tables", "write_report": ".tables",
}
__all__ = sorted(_WHERE)
__getattr__ = lazy_getattr(__name__, _WHERE)
