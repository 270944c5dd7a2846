"""SecurityAccess (UDS 0x27) seed and key: an HMAC of the seed with a per-device secret.

The controller sends a fresh random seed of :data:`SEED_BYTES` bytes; the tester answers with
``HMAC-SHA256(secret, seed)`` truncated to :data:`KEY_BYTES` bytes.  Someone who records any
number of seed/key pairs on the bus learns nothing that computes the key of the next seed (that
would need the secret, and HMAC does not give it back), and a 128-bit key is not guessed within
three attempts per second.  What the scheme does *not* do: protect the secret on the tester or
the controller, or stop a tester that has it; and a recorded pair is only good for its own seed,
which the controller never repeats (16 random bytes).

The secret (16..64 bytes, written as hex) is per device and set on both sides the same way, never
on the command line (where every user of the machine can read it in the process list):

* ``--secret-file FILE`` (``pneumohil firmware``, ``pneumohil flash``): a file holding the hex;
* else the environment variable ``PNEUMOHIL_SECRET`` (hex);
* else the built-in :data:`DEFAULT_SECRET`, which is public (it is in this source) and only for
  development, and only when asked for by name (``--dev-secret``); every use warns on stderr.
* Nothing of these: no secret.  ``pneumohil flash`` refuses to start; the controller runs, and
  refuses security access (NRC 0x22), so that nothing is written into it.

An empty ``--secret-file ''`` or ``$PNEUMOHIL_SECRET`` is refused by name, never "the default";
a secret file is a regular file of at most :data:`SECRET_FILE_MAX` bytes, refused (not cut) when
longer.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
import sys

from dbc.errors import ParameterError

__all__ = ["SEED_BYTES", "KEY_BYTES", "DEFAULT_SECRET", "SECRET_ENV", "key_from_seed", "keys_match",
           "load_secret", "parse_secret"]

log = logging.getLogger(__name__)

SEED_BYTES = 16
KEY_BYTES = 16
SECRET_ENV = "PNEUMOHIL_SECRET"
SECRET_MIN, SECRET_MAX = 16, 64
#: the largest secret file: 64 bytes of hex with room for a 0x, spaces and newlines; a longer one
#: is refused, never cut
SECRET_FILE_MAX = 512
#: where the public development secret is said to come from
DEV_SOURCE = "the public development secret (--dev-secret: anyone can compute its keys)"
#: public development secret: anyone can read it here; set your own for a real device
DEFAULT_SECRET = hashlib.sha256(b"pneumohil public development secret").digest()


def key_from_seed(seed: bytes, secret: bytes = DEFAULT_SECRET) -> bytes:
    """The key for ``seed``: HMAC-SHA256(secret, seed), first :data:`KEY_BYTES` bytes."""
    if not isinstance(secret, (bytes, bytearray)):
        raise ParameterError(f"the security secret must be bytes, got {type(secret).__name__}")
    return hmac.new(bytes(secret), bytes(seed), hashlib.sha256).digest()[:KEY_BYTES]


def keys_match(seed: bytes, key: bytes, secret: bytes) -> bool:
    """Compare in constant time (no timing hint about how many bytes were right)."""
    return hmac.compare_digest(bytes(key), key_from_seed(seed, secret))


def parse_secret(text: str, where: str) -> bytes:
    """Hex (whitespace ignored, optional 0x) -> 16..64 bytes, else ParameterError naming ``where``."""
    h = "".join(text.split())
    if h[:2].lower() == "0x":
        h = h[2:]
    try:
        secret = bytes.fromhex(h)
    except ValueError:
        raise ParameterError(f"{where}: the secret must be written as hex digits") from None
    if not SECRET_MIN <= len(secret) <= SECRET_MAX:
        raise ParameterError(f"{where}: the secret must be {SECRET_MIN}..{SECRET_MAX} bytes "
                             f"({2 * SECRET_MIN}..{2 * SECRET_MAX} hex digits), got {len(secret)}")
    return secret


def load_secret(path: str | None = None, env=None, dev: bool = False, *,
                required: bool = True) -> tuple[bytes | None, str]:
    """(secret, where it came from): ``path`` (``--secret-file``), else ``$PNEUMOHIL_SECRET``,
    else, only when asked for by name (``dev``, ``--dev-secret``), the public development secret
    with a warning on stderr.  None of them: ParameterError if ``required``, else (None, why)."""
    from dbc.options import read_text
    env = os.environ if env is None else env
    if path is not None:
        if not isinstance(path, str) or not path.strip():
            raise ParameterError("--secret-file: empty path (leave it out for $PNEUMOHIL_SECRET)")
        if dev:
            raise ParameterError("--secret-file and --dev-secret: choose one")
        text = read_text(path, "--secret-file", SECRET_FILE_MAX, encoding="ascii")
        mode = os.stat(path).st_mode
        if mode & (stat.S_IRGRP | stat.S_IROTH):
            log.warning("--secret-file %s can be read by other users (chmod 600 it)", path)
        return parse_secret(text, f"--secret-file {path}"), f"file {path}"
    if SECRET_ENV in env and dev:
        raise ParameterError(f"${SECRET_ENV} and --dev-secret: choose one (unset ${SECRET_ENV} to use the public "
                             "development secret)")
    if SECRET_ENV in env:
        if not env[SECRET_ENV].strip():
            raise ParameterError(f"${SECRET_ENV} is set but empty (unset it, or set the secret's hex)")
        return parse_secret(env[SECRET_ENV], f"${SECRET_ENV}"), f"${SECRET_ENV}"
    if dev:
        print(f"warning: security access uses {DEV_SOURCE}", file=sys.stderr, flush=True)
        return DEFAULT_SECRET, DEV_SOURCE
    why = f"no security secret: give --secret-file FILE, ${SECRET_ENV} (hex) or --dev-secret"
    if required:
        raise ParameterError(why)
    return None, why
