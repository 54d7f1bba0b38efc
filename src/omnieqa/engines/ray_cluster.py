"""Joining or starting the Ray cluster the Ray engine runs on, and keeping Ray's own output and error wrapping away
from the user: a local Ray binds 127.0.0.1 only, Ray Data's progress lines stay off the terminal, and the project's
errors raised on the cluster are found inside Ray's wrappers (`user_error`).
"""

from __future__ import annotations

import logging
import os
import socket
import sys

from ..checks import is_loopback
from ..errors import OmniEQAError
from . import EngineError


def _check_reachable(address: str, timeout: float = 3.0) -> None:
    """Fail fast on a host:port nobody listens on (ray.init would retry for a long time)."""
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise EngineError(f"--ray-address {address!r}: expected host:port, ray://host:port or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise EngineError(f"--ray-address {address}: no Ray cluster answers there ({exc.strerror or exc}); "
                          "start one with `ray start --head` or leave the option out for a local Ray") from None


def _on_loopback(address: str) -> bool:
    return is_loopback(address.removeprefix("ray://").rpartition(":")[0])


def loopback_only() -> None:
    """Make a local Ray advertise and bind 127.0.0.1 only. Ray resolves `_node_ip_address="127.0.0.1"` to the
    machine's outward address unless it believes clusters are off (its switch for laptops), so that switch is set:
    for this process (also when Ray is imported already) and, through the environment, for every process it
    starts."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


def connect(address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None) -> None:
    """Join the Ray cluster at `address`, or start a local one bound to 127.0.0.1 (no dashboard, no usage stats;
    `num_cpus`, `num_gpus`: its resources, default what the machine has). Nothing happens when this process is
    connected already."""
    if address not in (None, "auto"):
        _check_reachable(address)
    if address is None or _on_loopback(address):  # a cluster on 127.0.0.1: this driver must join it there too
        loopback_only()
    try:
        import ray
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install 'omnieqa[ray]'") from None
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is None:
        ray.init(num_cpus=num_cpus, num_gpus=num_gpus, _node_ip_address="127.0.0.1", include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
        return
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError) as exc:
        raise EngineError(f"--ray-address {address}: {str(exc).splitlines()[0]}") from None


def quiet_ray_data() -> None:
    """Keep Ray Data's INFO lines (execution plans, timings), its notices about its own progress bars and its
    reports of our users' errors off the terminal: our bar (`omnieqa.progress`) shows the run, such an error
    reaches the caller as itself (its map tasks raise the original exception: see `user_error`), and Ray Data's
    other warnings and errors still print; its full logs stay in the session's log folder."""
    import ray.data

    context = ray.data.DataContext.get_current()
    context.enable_progress_bars = False
    context.raise_original_map_exception = True
    for handler in logging.getLogger("ray.data").handlers:
        if handler.name == "console" and not any(isinstance(f, _RayDataConsole) for f in handler.filters):
            handler.setLevel(logging.WARNING)
            handler.addFilter(_RayDataConsole())


class _RayDataConsole(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if record.name.startswith("ray.data._internal.progress"):  # "progress bars disabled": ours show
            return False
        # Ray Data logs the exception it is about to raise (from inside its handler, so sys.exc_info has it)
        error = record.exc_info[1] if record.exc_info else sys.exc_info()[1]
        return error is None or user_error(error) is None


def user_error(exc: BaseException) -> OmniEQAError | None:
    """The project's own error (bad input: a corrupt frame, a missing checkpoint) that a Ray task or actor raised,
    found through Ray's wrappers (a RayTaskError's cause, chained exceptions); None when the cause is anything
    else (a bug, a lost node), which then keeps Ray's traceback. Actors raise their start-up errors from their
    first call (`ray_engine._starting`), since Ray keeps an actor's creation error only as text."""
    seen: set[int] = set()
    todo: list[BaseException | None] = [exc]
    while todo:
        error = todo.pop()
        if error is None or id(error) in seen:
            continue
        seen.add(id(error))
        wrapper = type(error).__module__.startswith("ray.")  # RayTaskError's dual class is also the cause's type
        if isinstance(error, OmniEQAError) and not wrapper:
            return error
        todo += [error.__context__, error.__cause__, getattr(error, "cause", None)]
    return None


def resources_text(resources: dict) -> str:
    """A cluster's CPUs and GPUs, for messages: "CPU 8, GPU 1"."""
    return ", ".join(f"{k} {v:g}" for k, v in sorted(resources.items()) if k in ("CPU", "GPU")) or "none"
