"""Bearer tokens of the planner server (``python -m traj_vln_mj.serve``) and of its clients.

A **token file** lists one token per line, optionally named: ``robot:TOKEN`` (the name is what
the server's access log and ``GET /whoami`` call the client; an unnamed token on the N-th token
line is called ``tokenN``). Blank lines and lines starting with ``#`` are ignored. A token is at
least :data:`MIN_TOKEN_CHARS` printable ASCII characters without spaces or ``:``; make one with
``python -c "import secrets; print(secrets.token_urlsafe(32))"``. The environment variable
:data:`TOKEN_ENV` holds one token the same way (named ``env`` when unnamed).

- The server (:func:`server_tokens`): ``--token-file FILE``, else :data:`TOKEN_ENV`, else none.
  :meth:`ServerTokens.client` compares a presented token with every listed one in constant time
  (``hmac.compare_digest`` of SHA-256 digests, so neither the length nor which token matched
  leaks through timing) and answers the matching token's name.
- A client (:func:`client_token`): ``--planner-token-file FILE`` (a file holding ONE token; a
  ``name:`` prefix is ignored, so a line copied from the server's file works), else
  :data:`TOKEN_ENV`, else none.

No message of this module (nor of the server and client) contains a token or any part of it:
errors name the file and the line number only.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from dataclasses import dataclass
from pathlib import Path

from traj_vln_mj.errors import ConfigError

#: The environment variable holding a token (server and clients).
TOKEN_ENV = "TRAJVLN_PLANNER_TOKEN"
#: Shortest token accepted (characters).
MIN_TOKEN_CHARS = 16
#: How to make a good token (quoted in errors and docs).
MAKE_TOKEN = 'python -c "import secrets; print(secrets.token_urlsafe(32))"'

_NAME = re.compile(r"[A-Za-z0-9_.@-]{1,64}")


class TokenError(ConfigError):
    """A token file or :data:`TOKEN_ENV` is unusable (names the file and line, never the token)."""


@dataclass(frozen=True)
class _Listed:
    name: str
    digest: bytes  # SHA-256 of the token: the token itself is not kept


@dataclass(frozen=True)
class ServerTokens:
    """The tokens a server accepts (see the module doc); ``source`` says where they came from."""

    listed: tuple[_Listed, ...]
    source: str

    @property
    def names(self) -> tuple[str, ...]:
        """The client names, in file order."""
        return tuple(t.name for t in self.listed)

    def client(self, presented: bytes | str) -> str | None:
        """The name of the listed token equal to ``presented``, None if none is (constant time:
        every listed token is compared, whatever matched)."""
        raw = presented if isinstance(presented, bytes) else presented.encode("utf-8", "replace")
        digest = hashlib.sha256(raw).digest()
        match = None
        for token in self.listed:
            if hmac.compare_digest(digest, token.digest):
                match = token.name
        return match


@dataclass(frozen=True)
class ClientToken:
    """The token a client sends, and where it came from (for errors: never the token)."""

    value: str
    source: str

    def __repr__(self) -> str:  # never print the token
        return f"ClientToken(source={self.source!r})"


def _parse_line(line: str, where: str, default_name: str) -> tuple[str, str]:
    """``name:token`` or ``token`` -> (name, token); errors name ``where``, never the token."""
    name, sep, token = line.partition(":")
    name, token = (name.strip(), token.strip()) if sep else (default_name, name.strip())
    if sep and not _NAME.fullmatch(name):
        raise TokenError(
            f"{where}: the name before ':' must be 1-64 letters, digits or _ . @ - (then the token)"
        )
    if not token:
        raise TokenError(f"{where}: no token after the name")
    if not (token.isascii() and token.isprintable()) or " " in token or ":" in token:
        raise TokenError(f"{where}: a token is printable ASCII without spaces or ':'")
    if len(token) < MIN_TOKEN_CHARS:
        raise TokenError(
            f"{where}: the token is shorter than {MIN_TOKEN_CHARS} characters; make one with "
            f"{MAKE_TOKEN}"
        )
    return name, token


def _token_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the token lines of a token file (blank and ``#`` lines skipped)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TokenError(f"token file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TokenError(f"token file {path} cannot be read ({type(exc).__name__})") from None
    lines = [(i, line.strip()) for i, line in enumerate(text.splitlines(), 1)]
    return [(i, line) for i, line in lines if line and not line.startswith("#")]


def readable_by_others(path: str | Path) -> bool:
    """Whether users other than the owner may read ``path`` (a token file should be mode 600)."""
    import stat

    return bool(stat.S_IMODE(Path(path).stat().st_mode) & (stat.S_IRGRP | stat.S_IROTH))


def _env_token() -> str | None:
    value = os.environ.get(TOKEN_ENV, "").strip()
    return value or None


def server_tokens(token_file: str | Path | None = None) -> ServerTokens | None:
    """The tokens a server accepts: ``token_file``'s, else :data:`TOKEN_ENV`'s, else None."""
    if token_file is not None:
        listed: list[_Listed] = []
        for n, (i, line) in enumerate(_token_lines(Path(token_file)), 1):
            name, token = _parse_line(line, f"token file {token_file} line {i}", f"token{n}")
            digest = hashlib.sha256(token.encode()).digest()
            if any(t.name == name for t in listed):
                raise TokenError(f"token file {token_file} line {i}: the name {name!r} is taken")
            if any(hmac.compare_digest(t.digest, digest) for t in listed):
                raise TokenError(f"token file {token_file} line {i}: that token is listed already")
            listed.append(_Listed(name, digest))
        if not listed:
            raise TokenError(f"token file {token_file} lists no token (one per line, [name:]token)")
        return ServerTokens(tuple(listed), f"token file {token_file}")
    value = _env_token()
    if value is None:
        return None
    name, token = _parse_line(value, TOKEN_ENV, "env")
    return ServerTokens((_Listed(name, hashlib.sha256(token.encode()).digest()),), TOKEN_ENV)


def client_token(token_file: str | Path | None = None) -> ClientToken | None:
    """The token a client sends: ``token_file``'s one token (a ``name:`` prefix ignored), else
    :data:`TOKEN_ENV`'s, else None."""
    if token_file is not None:
        lines = _token_lines(Path(token_file))
        if len(lines) != 1:
            raise TokenError(
                f"--planner-token-file {token_file} holds {len(lines)} tokens; it must hold "
                "exactly one (the client's)"
            )
        i, line = lines[0]
        _, token = _parse_line(line, f"token file {token_file} line {i}", "")
        return ClientToken(token, f"--planner-token-file {token_file}")
    value = _env_token()
    if value is None:
        return None
    _, token = _parse_line(value, TOKEN_ENV, "")
    return ClientToken(token, TOKEN_ENV)


__all__ = [
    "MAKE_TOKEN",
    "MIN_TOKEN_CHARS",
    "TOKEN_ENV",
    "ClientToken",
    "ServerTokens",
    "TokenError",
    "client_token",
    "readable_by_others",
    "server_tokens",
]
