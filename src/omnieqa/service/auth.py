"""Which tokens a server may start with, checked before anything of the serving stack is imported.

A server without a token answers everyone, so it binds only to a loopback address. A token is a password: an
empty or blank one would let every request in, and one that can reach the network must resist guessing, so off
loopback it has at least `MIN_PUBLIC_TOKEN` characters. It holds visible ASCII characters only, the ones that an
`Authorization` header and a cookie carry unchanged (HTTP strips spaces around a header's value and decodes it as
Latin-1, so a token with spaces or other characters would never match).
"""

from __future__ import annotations

from ..checks import is_loopback
from ..errors import ParameterError

MIN_PUBLIC_TOKEN = 16


def check_token(token: str | None, host: str | None = None) -> str | None:
    """`token` if a server bound to `host` may use it (None: no token, allowed on loopback only); raises
    ParameterError saying why not, without repeating the token. host None: the address is not known yet (the
    app's own check), so only the rules that hold everywhere apply."""
    public = host is not None and not is_loopback(host)
    if token is None:
        if public:
            raise ParameterError(f"--host {host} is not a loopback address: a token is required there "
                                 f"(--token or $OMNIEQA_TOKEN, at least {MIN_PUBLIC_TOKEN} characters)")
        return None
    if not token.strip():
        raise ParameterError("--token is empty or blank, which would let every request in: give a real token, "
                             "or none to serve on loopback without one")
    if not all("!" <= c <= "~" for c in token):
        raise ParameterError("--token may hold only visible ASCII characters (no spaces): a header or cookie "
                             "would not carry the others unchanged")
    if public and len(token) < MIN_PUBLIC_TOKEN:
        raise ParameterError(f"--token has {len(token)} characters; off loopback (--host {host}) it needs at "
                             f"least {MIN_PUBLIC_TOKEN}, such as `openssl rand -hex 16` prints")
    return token
