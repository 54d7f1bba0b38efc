"""omnieqa: question-conditioned viewpoint selection from omnidirectional episodes."""

__version__ = "0.1.0"
