"""The scoring rows of views outside a memory's layout (refinement's probes), each view's computed once per memory.

Why: refinement scores 50-150 probe views a question, in a few rounds of 5-40. Each round took the views'
features from the memory (`EpisodeMemory.view_features`) and had the model prepare and embed them, though both
are question-independent; at a round's size these small tensor operations cost more than the scoring (lite's
log-lift of 13 views took 0.8-8 ms on a 2-core machine shared with other jobs, 0.04 ms with torch on one thread:
its two threads wait for each other). So each probed view's prepared features and embedding are kept with the
memory they came from, as `EpisodeMemory.scoring_features` keeps the layout views', and a later round, of this
question or another, only stacks them and scores.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Sequence

import numpy as np

from .models.base import Features, concat_features
from .views import CandidateView

#: a memory's rows kept at most (lite: 18 KB a view, so about 1800 views, the probes of some 20 questions)
BUDGET = 32 << 20


class ProbeRows:
    """Prepared features ({key: (1, ...) tensor}) and (D,) embedding of the probed views of one memory, the latest
    used last, up to `budget` bytes. Thread-safe. Each memory object holds its own (`EpisodeMemory.probes`): rows
    are known by the view alone, which names the same pixels only within one memory (an extended memory, another
    episode's or another model's, is another object)."""

    def __init__(self, budget: int = BUDGET):
        self.budget = budget
        self._rows: OrderedDict[CandidateView, tuple[Features, np.ndarray]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, memory, views: Sequence[CandidateView]) -> tuple[Features, np.ndarray]:
        """(`memory.model.prepare`d features (P, ...), `memory.model.embed` embeddings (P, D)) of `views`, in order;
        those not kept yet are taken from `memory.view_features` and prepared and embedded in one batch."""
        with self._lock:
            rows = {v: self._rows[v] for v in views if v in self._rows}
        todo = list(dict.fromkeys(v for v in views if v not in rows))
        if todo:
            features = memory.view_features(todo)
            prepared, embedded = memory.model.prepare(features), memory.model.embed(features)
            for i, view in enumerate(todo):
                rows[view] = ({k: t[i:i + 1].clone() for k, t in prepared.items()}, embedded[i].copy())
        with self._lock:
            for view in views:
                self._keep(view, rows[view])
        return concat_features([rows[v][0] for v in views]), np.stack([rows[v][1] for v in views])

    def _keep(self, view: CandidateView, row: tuple[Features, np.ndarray]) -> None:
        if view in self._rows:
            self._rows.move_to_end(view)
            return
        self._rows[view] = row
        self._bytes += _nbytes(row)
        while self._bytes > self.budget and len(self._rows) > 1:
            self._bytes -= _nbytes(self._rows.popitem(last=False)[1])


def _nbytes(row: tuple[Features, np.ndarray]) -> int:
    return sum(t.nbytes for t in row[0].values()) + row[1].nbytes
