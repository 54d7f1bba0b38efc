"""Which tokens `omnieqa serve` and `create_app` take, and that `serve` refuses a bad --host/--token in one line
before importing its serving stack."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from omnieqa.errors import ParameterError
from omnieqa.service.auth import MIN_PUBLIC_TOKEN, check_token


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "0.0.0.0", "192.168.1.20", "::"])
def test_empty_blank_and_unsendable_tokens_are_refused_everywhere(host):
    for bad, message in [("", "empty or blank"), ("   ", "empty or blank"), ("\t\n", "empty or blank"),
                         ("two words here, long enough", "visible ASCII"),
                         ("tökén-tökén-tökén-tökén", "visible ASCII")]:
        with pytest.raises(ParameterError, match=message):
            check_token(bad, host)


def test_off_loopback_a_token_is_required_and_long():
    for host in ("0.0.0.0", "::", "10.0.0.5", "myhost"):
        with pytest.raises(ParameterError, match=f"--host {host} is not a loopback address: a token is required"):
            check_token(None, host)
        with pytest.raises(ParameterError, match=f"has {MIN_PUBLIC_TOKEN - 1} characters; off loopback"):
            check_token("x" * (MIN_PUBLIC_TOKEN - 1), host)
        assert check_token("x" * MIN_PUBLIC_TOKEN, host) == "x" * MIN_PUBLIC_TOKEN
    for host in ("127.0.0.1", "127.5.0.1", "localhost", "::1"):
        assert check_token(None, host) is None and check_token("s3cret", host) == "s3cret"
    assert check_token("s3cret") == "s3cret"  # the address unknown (create_app): only the rules for everywhere


def test_create_app_refuses_an_empty_token_instead_of_serving_without_one(tmp_path):
    pytest.importorskip("fastapi", reason="the [serve] extra is not installed")
    from omnieqa.service import create_app

    for bad in ("", "  "):
        with pytest.raises(ParameterError, match="empty or blank"):
            create_app(object(), token=bad)  # refused before the service is touched


# Runs `omnieqa serve` in a fresh interpreter for each argument list, and reports each one's exit code and stderr,
# and which heavy modules the refusals imported.
_CHILD = """import contextlib, io, json, sys
from omnieqa.cli import app
runs = []
for args in json.loads(sys.argv[1]):
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        try:
            app(["serve", *args])
            code = 0
        except SystemExit as exc:
            code = exc.code
    runs.append([code, stderr.getvalue()])
heavy = ["fastapi", "uvicorn", "torch", "omnieqa.models", "omnieqa.service.app", "omnieqa.service.core"]
print(json.dumps({"runs": runs, "imported": [m for m in heavy if m in sys.modules]}))
"""


def test_serve_refuses_bad_hosts_and_tokens_first_in_one_line(tmp_path):
    cache = tmp_path / "cache"
    cases = [
        (["--host", "0.0.0.0"], "--host 0.0.0.0 is not a loopback address: a token is required there"),
        (["--host", "0.0.0.0", "--token", ""], "--token is empty or blank"),
        (["--host", "0.0.0.0", "--token", "short-token"], "--token has 11 characters; off loopback (--host 0.0.0.0)"),
        (["--token", "   "], "--token is empty or blank"),
        (["--token", "not ascii é"], "--token may hold only visible ASCII characters"),
    ]
    argv = [[*args, "--cache", str(cache), "--model", "lite"] for args, _ in cases]
    env = {k: v for k, v in os.environ.items() if k != "OMNIEQA_TOKEN"}  # it would stand in for --token
    child = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(argv)], capture_output=True, text=True, env=env)
    assert child.returncode == 0, child.stderr
    report = json.loads(child.stdout)
    for (args, message), (code, stderr) in zip(cases, report["runs"]):
        assert code == 2, (args, stderr)
        assert stderr.count("\n") == 1 and stderr.startswith(f"error: {message}"), (args, stderr)
    assert report["imported"] == [], "refused before the serving stack or a model was imported"
    assert not cache.exists(), "nothing was written"
