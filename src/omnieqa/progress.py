"""Progress bars for long work (Rich), silent when disabled or when output is not a terminal."""

from __future__ import annotations

from typing import Callable, Iterable, Iterator, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from .collector import work_begins

T = TypeVar("T")


def progress_bar(items: Iterable[T], total: int | None = None, description: str = "working",
                 enabled: bool = True, status: Callable[[], str] | None = None) -> Iterator[T]:
    """Iterate `items`, showing a bar on stderr; `status()` (e.g. the loss) is shown after each item. Long work
    begins here: the cycle collector that start-up paused is on again (`collector`)."""
    work_begins()
    if not enabled:
        yield from items
        return
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=False) as progress:
        task = progress.add_task(description, total=total)
        for item in items:
            yield item
            progress.advance(task)
            if status is not None:
                progress.update(task, description=f"{description} {status()}")
