"""Authenticated links: a run key, and a short MAC on every SimState, Features and Action.

DDS Security (SROS2) is not built into the Fast DDS of the ROS wheels this project uses, and
rclpy tells a subscriber nothing about who published a sample, so any participant on the
domain could answer a state with a well-formed message of the right episode and step and be
acted on first. The links authenticate themselves instead:

- **Run key** (:class:`RunKey`): 32 random bytes and a 16-byte run nonce (``secrets``), in a
  key file of mode 0600 that only the run's nodes read (``key_file`` parameter; ``dfc run``
  writes a fresh one per run into its workdir, ``--key-file`` shares one, e.g. across hosts).
  A key file readable by group or others is refused, like an ssh key.
- **Tag**: the last field of each message, ``uint8[8] tag`` (a fixed array: 8 CDR bytes, no
  length prefix; see docs/reliability.md for the bounded-sequence alternative, measured).
  ``tag = HMAC-SHA256(K, kind || CDR bytes before the tag)[:8]`` where ``K =
  HMAC-SHA256(key, "dfc_ros link v1" || nonce)`` and ``kind`` is one byte per message type.
  The MAC covers every byte the receiver deserializes: the encapsulation header, the header
  (stamp, frame_id), episode, step and every other field; the nonce binds it to the run (a
  message recorded in another run fails even under the same key), the kind byte to its type
  (a SimState's bytes do not pass as Features).
- **Checked on the raw bytes**, before deserialization and before anything touches the
  receiver's state: :meth:`LinkAuth.check` finds the tag by walking the type's CDR layout
  (bounds-checked: frame_id and payload lengths are read from MACed bytes, so nobody can move
  the tag) and allows only the 0..3 zero bytes of padding DDS may add after it. Failures are
  ``("undecodable" | "no_tag" | "bad_tag", text)``, counted by reason by each receiver.

Replays: of another run's messages, fail (nonce); within a run, a replayed message is a
duplicate the receivers' order rules reject (episode / step, and the stamps the MAC protects).
Nothing here hides the contents (no encryption) or stops a flood; see docs/reliability.md.

ROS-free and cheap: ``sign`` and ``check`` are a few microseconds a message (``bench/auth.py``).
"""

from __future__ import annotations

import hmac
import json
import os
import secrets
import stat
import struct
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

TAG_BYTES: int = 8  # HMAC-SHA256 truncated to 64 bits
SCHEME: str = "HMAC-SHA256/64"
KEY_BYTES: int = 32
NONCE_BYTES: int = 16
KEY_FILE_VERSION: int = 1
_LABEL = b"dfc_ros link v1"
_NO_TAG = bytes(TAG_BYTES)


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, readable by others, malformed): one line."""


@dataclass(frozen=True)
class RunKey:
    """One run's secret key and its (public) nonce."""

    key: bytes
    nonce: bytes

    def __post_init__(self) -> None:
        if len(self.key) != KEY_BYTES or len(self.nonce) != NONCE_BYTES:
            raise KeyFileError(f"a run key is {KEY_BYTES} bytes and its nonce {NONCE_BYTES}, "
                               f"got {len(self.key)} and {len(self.nonce)}")

    @classmethod
    def new(cls) -> RunKey:
        """A fresh random key and nonce (``secrets``)."""
        return cls(secrets.token_bytes(KEY_BYTES), secrets.token_bytes(NONCE_BYTES))


def write_key_file(path: str | os.PathLike[str], key: RunKey | None = None) -> RunKey:
    """Write ``key`` (default: a new one) to a new file of mode 0600; refuses to overwrite."""
    key = key or RunKey.new()
    text = json.dumps({"dfc_run_key": KEY_FILE_VERSION, "scheme": SCHEME, "key": key.key.hex(),
                       "nonce": key.nonce.hex()}) + "\n"
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except FileExistsError:
        raise KeyFileError(f"key file {path} already exists") from None
    except OSError as e:
        raise KeyFileError(f"cannot create key file {path}: {e.strerror}") from None
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)  # whatever the umask
        f.write(text)
    return key


def read_key_file(path: str | os.PathLike[str]) -> RunKey:
    """The run key in ``path``; :class:`KeyFileError` if missing, not a regular file, readable
    or writable by group or others, or malformed."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise KeyFileError(f"key file {p} not found") from None
    except OSError as e:
        raise KeyFileError(f"key file {p}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {p} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {p} is accessible by group or others (mode {stat.S_IMODE(st.st_mode):04o}): "
                           f"chmod 600 it")
    try:
        data = json.loads(p.read_text())
        if data.get("dfc_run_key") != KEY_FILE_VERSION:
            raise ValueError(f"not a version-{KEY_FILE_VERSION} dfc run key")
        return RunKey(bytes.fromhex(data["key"]), bytes.fromhex(data["nonce"]))
    except KeyFileError:
        raise
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise KeyFileError(f"key file {p} is malformed ({type(e).__name__}: {e})") from None


def ensure_key_file(path: str | os.PathLike[str]) -> RunKey:
    """The key in ``path``, written there first (fresh, mode 0600) if the file does not exist."""
    if not os.path.lexists(path):
        try:
            return write_key_file(path)
        except KeyFileError:
            if not os.path.lexists(path):
                raise
    return read_key_file(path)


# -- where the tag is -----------------------------------------------------------------------------

# Field kinds after the std_msgs/Header (stamp: int32 sec, uint32 nanosec; string frame_id):
# (CDR alignment, size); size None: a uint8 sequence (uint32 length + that many bytes).
_U8, _U32, _F32, _F64, _SEQ_U8 = (1, 1), (4, 4), (4, 4), (8, 8), (4, None)


class Kind(Enum):
    """The authenticated message types: their MAC domain byte and CDR layout before the tag."""

    SIM_STATE = (b"S", (_U32, _U32, _F64, _F64, _F64, _F64, _U8, _F32, _U8, _U8, _U8, _U8))
    FEATURES = (b"F", (_U32, _U32, _U8, _SEQ_U8))
    ACTION = (b"A", (_U32, _U32, _U8, _F32, _F32, _U8))

    @property
    def domain(self) -> bytes:
        return self.value[0]

    @property
    def fields(self) -> tuple[tuple[int, int | None], ...]:
        return self.value[1]


def tag_offset(kind: Kind, data: bytes) -> int:
    """Offset of the tag in serialized ``data`` of ``kind`` (plain CDR, either byte order),
    found by walking the layout; ``ValueError`` (one line) if the bytes cannot hold one."""
    n = len(data)
    if n < 16:
        raise ValueError(f"{n} bytes: shorter than a message header")
    if data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f"encapsulation {data[:2].hex()} is not plain CDR")
    order = "<I" if data[1] == 1 else ">I"
    # Positions are relative to the end of the 4-byte encapsulation header (CDR alignment).
    body = n - 4
    (strlen,) = struct.unpack_from(order, data, 12)
    pos = 12 + strlen
    if pos > body:
        raise ValueError(f"frame_id length {strlen} exceeds the {n}-byte message")
    for align, size in kind.fields:
        pos += -pos % align
        if size is None:
            if pos + 4 > body:
                raise ValueError(f"{n} bytes: too short for the fields before the tag")
            (size,) = struct.unpack_from(order, data, 4 + pos)
            pos += 4
        pos += size
        if pos > body:
            raise ValueError(f"{n} bytes: too short for the fields before the tag")
    if pos + TAG_BYTES > body:
        raise ValueError(f"{n} bytes: too short for the {TAG_BYTES}-byte tag")
    return 4 + pos


class LinkAuth:
    """Sign what a node sends, check what it receives (see the module doc). ``LinkAuth(None)``
    is the switched-off scheme: ``sign`` returns the bytes as they are (an all-zero tag) and
    ``check`` accepts everything."""

    def __init__(self, key: RunKey | None) -> None:
        self.key = key
        self.enabled = key is not None
        self._base: dict[Kind, hmac.HMAC] = {}
        if key is not None:
            k = hmac.digest(key.key, _LABEL + key.nonce, "sha256")
            self._base = {kind: hmac.new(k, kind.domain, "sha256") for kind in Kind}

    @classmethod
    def from_key_file(cls, path: str | os.PathLike[str] | None) -> LinkAuth:
        """From a key file; an empty path switches authentication off."""
        return cls(read_key_file(path) if path else None)

    def describe(self) -> str:
        if self.key is None:
            return "authentication off"
        return f"authentication {SCHEME}, run nonce {self.key.nonce.hex()[:8]}..."

    def _mac(self, kind: Kind, prefix: bytes | memoryview) -> bytes:
        h = self._base[kind].copy()
        h.update(prefix)
        return h.digest()[:TAG_BYTES]

    def sign(self, kind: Kind, data: bytes) -> bytes:
        """``data`` (a message of ``kind`` just serialized with its tag left zero, which our
        serializer puts in the last 8 bytes) with its tag filled in."""
        if self.key is None:
            return data
        body = memoryview(data)[: len(data) - TAG_BYTES]
        return bytes(body) + self._mac(kind, body)

    def check(self, kind: Kind, data: bytes) -> tuple[str, str] | None:
        """``(reason, text)`` if ``data`` is not a message of ``kind`` signed with this run's
        key, else None. Reasons: ``undecodable`` (no tag where the layout puts it, or bytes
        after it other than DDS's zero padding), ``no_tag`` (all zero: the sender runs without
        a key), ``bad_tag`` (another key or run, or altered)."""
        if self.key is None:
            return None
        try:
            at = tag_offset(kind, data)
        except ValueError as e:
            return "undecodable", str(e)
        end = at + TAG_BYTES
        if len(data) - end > 3 or any(data[end:]):
            return "undecodable", f"{len(data) - end} bytes after the tag that are not padding"
        tag = data[at:end]
        if tag == _NO_TAG:
            return "no_tag", "the tag is all zero: the sender runs without the run key (--no-auth?)"
        if not hmac.compare_digest(tag, self._mac(kind, memoryview(data)[:at])):
            return "bad_tag", "the tag does not match: another key or run, or an altered message"
        return None
