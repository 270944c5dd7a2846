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
  development: the controller logs a warning when it uses it.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat

from dbc.errors import ParameterError

__all__ = ["SEED_BYTES", "KEY_BYTES", "DEFAULT_SECRET", "SECRET_ENV", "key_from_seed", "keys_match",
           "load_secret", "parse_secret"]

log = logging.getLogger(__name__)

SEED_BYTES = 16
KEY_BYTES = 16
SECRET_ENV = "PNEUMOHIL_SECRET"
SECRET_MIN, SECRET_MAX = 16, 64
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


def load_secret(path: str | None = None, env=None) -> tuple[bytes, str]:
    """(secret, where it came from): ``path``, else ``$PNEUMOHIL_SECRET``, else the public default."""
    env = os.environ if env is None else env
    if path:
        try:
            with open(path, encoding="ascii") as f:
                text = f.read(4096)
            mode = os.stat(path).st_mode
        except (OSError, UnicodeDecodeError) as e:
            raise ParameterError(f"--secret-file {path}: cannot be read ({getattr(e, 'strerror', None) or e})") from None
        if mode & (stat.S_IRGRP | stat.S_IROTH):
            log.warning("--secret-file %s can be read by other users (chmod 600 it)", path)
        return parse_secret(text, f"--secret-file {path}"), f"file {path}"
    if env.get(SECRET_ENV):
        return parse_secret(env[SECRET_ENV], f"${SECRET_ENV}"), f"${SECRET_ENV}"
    return DEFAULT_SECRET, "the built-in development secret (public: set --secret-file or $PNEUMOHIL_SECRET)"
