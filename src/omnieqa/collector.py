"""Python's cycle collector kept off while a command starts, and kept off the start-up's objects after.

A command's start-up imports torch and its peers: about 200,000 long-lived objects. Each full collection that
these allocations trigger walks all of them and finds next to nothing to free (a warm `omnieqa select --model
lite` spent 0.41 s in 440 collections, 0.28 s of it in three full ones), and the interpreter's own collections
when it exits walk them once more only to free memory that the OS takes back anyway (0.3 s after `import torch`).
Reference counting frees everything that is not in a cycle whether the collector runs or not.

So a command starts with the collector off. Where its work begins (a checkpoint loads: `models.hub.
load_pretrained`; a long loop starts: `progress.progress_bar`; a server starts: `service.app.serve`), the
objects alive then are frozen (`gc.freeze`: no collection walks them again) and the collector is on again, so a
run of hours collects the cycles it makes as any Python process does. When the command returns in a process that
goes on (the app called in-process), the frozen objects are unfrozen, so nothing of the command stays
uncollectable; a process that exits freezes what is left before the interpreter's shutdown collections.
"""

from __future__ import annotations

import atexit
import contextlib
import gc

_paused = False
_froze = False
_exit_registered = False


@contextlib.contextmanager
def paused_during_startup():
    """Run the block with the cycle collector off until `work_begins()` or the block's end, whichever is first.
    A collector that is already off (the caller's choice) stays off, and one that is on is on again after."""
    global _paused, _froze, _exit_registered
    if not gc.isenabled() or _paused:
        yield
        return
    if not _exit_registered:
        _exit_registered = True
        atexit.register(gc.freeze)
    gc.disable()
    _paused = True
    try:
        yield
    finally:
        _paused = False
        if _froze:
            _froze = False
            gc.unfreeze()
        gc.enable()


def work_begins() -> None:
    """Work begins: if start-up paused the collector, freeze the objects alive now and turn it back on (a no-op
    otherwise). Called where a checkpoint loads, a long loop starts or a server starts."""
    global _paused, _froze
    if _paused:
        _paused = False
        _froze = True
        gc.freeze()
        gc.enable()
