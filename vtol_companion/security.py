"""Pure security helpers shared by the controller and the SITL plant: signing keys, fingerprints, the
MAVLink 2 signature check, and who may command.

No pymavlink (the MAVLink faces plug these helpers in), no logging, no sockets; the only clock is injected
(``now_10us``). Key files hold 32 bytes, raw or as 64 hex digits, or PX4's 40-byte
``mavlink-signing-key.bin`` (key, then a uint64 timestamp). The key never leaves this module as text: its
``repr``/``str`` and :meth:`SigningKey.to_dict` show only its SHA-256 fingerprint (that of a raw key file
equals ``sha256sum FILE``). :class:`SignatureVerifier` follows the MAVLink 2 signing spec and touches its
stream table only after a signature matched (pymavlink 2.4.x records the timestamp first, so one forged
frame can lock the real sender out); docs/signing.md has the details.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from vtol_companion.errors import ConfigError

SIGNING_KEY_LEN = 32
# MAVLink signing timestamps count 10 µs units since 2015-01-01T00:00:00Z.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
# A new stream's first timestamp may lag the local clock by at most one minute (the spec's 6,000,000).
REPLAY_WINDOW_10US = 6_000_000
# Messages PX4 (v1.17+) accepts unsigned even with signing on: HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE,
# COLLISION. Numeric ids because this module does not import pymavlink.
PX4_UNSIGNED_ALLOWED_MSG_IDS = frozenset({0, 109, 246, 247})
# The controller accepts nothing unsigned: a signing autopilot (PX4 v1.17+, the SITL) signs everything it
# sends, HEARTBEAT included, and an unsigned HEARTBEAT could still steal the learned sysid.
CONTROLLER_UNSIGNED_ALLOWED_MSG_IDS: frozenset[int] = frozenset()

_MAX_KEY_FILE_BYTES = 4096  # a key file is 32, 40 or 65 bytes; refuse to read anything large
_PX4_KEY_FILE_LEN = 40  # PX4 v1.17+ SD-card file: 32-byte key + uint64 little-endian timestamp
_V2_MAGIC = 0xFD
_V2_HEADER_LEN = 10
_CRC_LEN = 2
_SIGNATURE_BLOCK_LEN = 13  # link id (1) + timestamp (6) + signature (6)
_IFLAG_SIGNED = 0x01


def signing_timestamp_10us(unix_time_s: float) -> int:
    """The MAVLink signing timestamp (10 µs units since 2015-01-01) for a Unix time."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def wall_clock_10us() -> int:
    """The local signing clock from the wall clock (the default for :class:`SignatureVerifier`)."""
    return signing_timestamp_10us(time.time())


@dataclass(frozen=True)
class SigningKey:
    """A 32-byte MAVLink 2 signing secret. Its text forms show only the fingerprint."""

    secret: bytes = field(repr=False)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != SIGNING_KEY_LEN:
            n = len(self.secret) if isinstance(self.secret, bytes | bytearray) else type(self.secret).__name__
            raise ConfigError(f"signing key {self.source}: must be exactly {SIGNING_KEY_LEN} bytes, got {n}")
        if not any(self.secret):
            # An all-zero key is how SETUP_SIGNING disables signing: never a real secret.
            raise ConfigError(f"signing key {self.source}: is all zeros (that disables signing); generate a key")

    @property
    def fingerprint(self) -> str:
        """SHA-256 of the key in hex (equals ``sha256sum`` of a raw key file); safe to log."""
        return hashlib.sha256(self.secret).hexdigest()

    @property
    def fingerprint_short(self) -> str:
        return "sha256:" + self.fingerprint[:16]

    def to_dict(self) -> dict[str, str]:
        """What may be logged or recorded about the key: never the key."""
        return {"fingerprint_sha256": self.fingerprint, "source": self.source}

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint_short}, source={self.source!r})"

    __str__ = __repr__


def load_signing_key(path: str | os.PathLike[str], *, require_private: bool = True) -> SigningKey:
    """Read a key file: 32 raw bytes, 64 hex digits or PX4's 40-byte key file.

    Every problem is one ConfigError naming the file.

    With ``require_private`` (the default) a file readable or writable by group or others is refused, as
    ssh does for private keys: a key anyone on the companion can read protects nothing.
    """
    text = os.fspath(path)
    if not text:
        raise ConfigError("signing key: no file given")
    p = Path(text)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ConfigError(f"signing key {text}: file does not exist") from None
    except OSError as exc:
        raise ConfigError(f"signing key {text}: cannot stat: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"signing key {text}: not a regular file")
    if st.st_size > _MAX_KEY_FILE_BYTES:
        raise ConfigError(f"signing key {text}: {st.st_size} bytes is far too large for a 32-byte key")
    if require_private and st.st_mode & 0o077:
        raise ConfigError(
            f"signing key {text}: permissions {stat.S_IMODE(st.st_mode):04o} let group/others access it; "
            f"run chmod 600 {text}"
        )
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"signing key {text}: cannot read: {exc.strerror}") from None
    return SigningKey(_decode_key_bytes(data, text), source=text)


def _decode_key_bytes(data: bytes, source: str) -> bytes:
    if len(data) == SIGNING_KEY_LEN:
        return data
    if len(data) == _PX4_KEY_FILE_LEN:
        return data[:SIGNING_KEY_LEN]
    stripped = data.strip()
    if len(stripped) == 2 * SIGNING_KEY_LEN:
        try:
            return bytes.fromhex(stripped.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
        raise ConfigError(f"signing key {source}: 64 characters but not hexadecimal digits")
    raise ConfigError(
        f"signing key {source}: must hold exactly {SIGNING_KEY_LEN} raw bytes, {2 * SIGNING_KEY_LEN} hex digits "
        f"or PX4's {_PX4_KEY_FILE_LEN}-byte key file, found {len(data)} bytes"
    )


def key_from_passphrase(passphrase: str) -> SigningKey:
    """The key MAVProxy (``signing setup PASSPHRASE``) and QGroundControl derive: SHA-256 of the passphrase."""
    if not passphrase:
        raise ConfigError("signing passphrase: empty")
    return SigningKey(hashlib.sha256(passphrase.encode("utf-8")).digest(), source="<passphrase>")


def write_key_file(path: str | os.PathLike[str], secret: bytes | None = None) -> SigningKey:
    """Create a new raw key file with mode 0600 (refuses to overwrite). A fresh random key by default."""
    secret = secrets.token_bytes(SIGNING_KEY_LEN) if secret is None else secret
    key = SigningKey(secret, source=os.fspath(path))
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(f"signing key {os.fspath(path)}: already exists, not overwriting") from None
    except OSError as exc:
        raise ConfigError(f"signing key {os.fspath(path)}: cannot create: {exc.strerror}") from None
    with os.fdopen(fd, "wb") as fh:
        fh.write(key.secret)
    return key


def unsigned_filter(allowed_msg_ids: Iterable[int]) -> Callable[[object, int], bool]:
    """An ``allow_unsigned_callback`` for pymavlink's ``setup_signing``: accept only these message ids
    unsigned (pymavlink also asks it about frames whose signature failed)."""
    allowed = frozenset(int(i) for i in allowed_msg_ids)

    def accept(_mav: object, msg_id: int) -> bool:
        return msg_id in allowed

    return accept


def install_signing(
    mav: object,
    key: SigningKey,
    *,
    allowed_unsigned_msg_ids: Iterable[int],
    link_id: int = 0,
    now_10us: Callable[[], int] | None = None,
) -> SignatureVerifier:
    """Turn signing on for a pymavlink ``MAVLink`` object (passed in: this module does not import pymavlink).

    Everything it packs afterwards is signed (timestamps from the wall clock, then +1 per frame, as
    pymavlink does); everything it decodes must carry a good signature checked by a
    :class:`SignatureVerifier` (not pymavlink's own check, see the module docstring), except the given
    message ids, which are also accepted unsigned. Returns the verifier (its counters say what was refused).
    """
    if not 0 <= link_id <= 255:
        raise ConfigError(f"signing link_id {link_id} out of range 0..255")
    clock = now_10us or wall_clock_10us
    verifier = SignatureVerifier(key, now_10us=clock)
    signing = mav.signing  # type: ignore[attr-defined]
    signing.secret_key = key.secret
    signing.sign_outgoing = True
    signing.link_id = link_id
    signing.timestamp = clock()
    signing.allow_unsigned_callback = unsigned_filter(allowed_unsigned_msg_ids)
    mav.check_signature = verifier.pymavlink_check  # type: ignore[attr-defined]
    return verifier


def signing_stats(mav: object, verifier: SignatureVerifier) -> dict[str, int]:
    """Counters of a MAVLink object set up by :func:`install_signing` (for logs and status messages)."""
    signing = mav.signing  # type: ignore[attr-defined]
    return {
        "signed_ok": verifier.counters["ok"],
        "bad_signature": verifier.counters["bad_signature"],
        "replayed": verifier.counters["replayed"],
        "stale": verifier.counters["stale"],
        "rejected": int(signing.reject_count),  # every frame refused: unsigned or badly signed, not allowed
        "unsigned_accepted": int(signing.unsigned_count),  # allowed unsigned (e.g. HEARTBEAT on the plant)
    }


# --------------------------------------------------------------------------------------------- signatures


class SignatureVerifier:
    """Checks MAVLink 2 frame signatures as the spec says, counting every outcome.

    ``check(frame)`` returns one of ``"ok"``, ``"unsigned"``, ``"malformed"``, ``"bad_signature"``,
    ``"replayed"`` (timestamp not newer than the stream's last), ``"stale"`` (a new stream more than the
    window behind the local clock) or ``"too_many_streams"``. Only ``"ok"`` updates the stream table and
    the local clock, so forged frames cannot poison either.

    :meth:`pymavlink_check` has the signature of ``MAVLink.check_signature(msgbuf, srcSystem,
    srcComponent)``; assigning it to a MAVLink object's ``check_signature`` makes pymavlink use this check.
    """

    OUTCOMES = ("ok", "unsigned", "malformed", "bad_signature", "replayed", "stale", "too_many_streams")

    def __init__(
        self,
        key: SigningKey,
        *,
        now_10us: Callable[[], int] = wall_clock_10us,
        window_10us: int = REPLAY_WINDOW_10US,
        max_streams: int = 256,
    ) -> None:
        if window_10us < 0:
            raise ConfigError(f"signature window_10us must be >= 0, got {window_10us}")
        if max_streams < 1:
            raise ConfigError(f"signature max_streams must be >= 1, got {max_streams}")
        self._secret = key.secret
        self._now_10us = now_10us
        self._window_10us = window_10us
        self._max_streams = max_streams
        self._streams: dict[tuple[int, int, int], int] = {}
        self._highest_seen_10us = 0
        self.counters: dict[str, int] = dict.fromkeys(self.OUTCOMES, 0)

    @property
    def local_timestamp_10us(self) -> int:
        """The local signing clock: the wall clock, never behind the newest valid timestamp seen."""
        return max(self._now_10us(), self._highest_seen_10us)

    def stream_count(self) -> int:
        return len(self._streams)

    def check(self, frame: bytes | bytearray) -> str:
        outcome = self._check(bytes(frame))
        self.counters[outcome] += 1
        return outcome

    def pymavlink_check(self, msgbuf: bytes | bytearray, src_system: int, src_component: int) -> bool:
        # pymavlink has parsed sysid/compid from the same bytes the signature covers; _check re-reads them.
        del src_system, src_component
        return self.check(msgbuf) == "ok"

    def _check(self, frame: bytes) -> str:
        if len(frame) < _V2_HEADER_LEN + _CRC_LEN or frame[0] != _V2_MAGIC:
            return "malformed"
        if not frame[2] & _IFLAG_SIGNED:
            return "unsigned"
        if len(frame) != _V2_HEADER_LEN + frame[1] + _CRC_LEN + _SIGNATURE_BLOCK_LEN:
            return "malformed"
        expected = hashlib.sha256(self._secret + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return "replayed"
        else:
            if timestamp + self._window_10us < self.local_timestamp_10us:
                return "stale"
            if len(self._streams) >= self._max_streams:
                return "too_many_streams"
        self._streams[stream] = timestamp
        self._highest_seen_10us = max(self._highest_seen_10us, timestamp)
        return "ok"


# ------------------------------------------------------------------------------------------ who may command


@dataclass(frozen=True)
class AllowList:
    """The (sysid, compid) pairs whose commands are obeyed; ``None`` in a pair means any value."""

    pairs: tuple[tuple[int | None, int | None], ...]

    def __post_init__(self) -> None:
        if not self.pairs:
            raise ConfigError("allow list: empty (nobody could command); give at least one SYSID:COMPID")
        for pair in self.pairs:
            for what, v in zip(("sysid", "compid"), pair, strict=True):
                if v is not None and not (isinstance(v, int) and 0 <= v <= 255):
                    raise ConfigError(f"allow list: {what} {v!r} out of range 0..255")

    @classmethod
    def parse(cls, spec: str) -> AllowList:
        """``"255:190,1:191"``; ``*`` is a wildcard (``"255:*"``). Errors name the bad entry."""
        if not isinstance(spec, str) or not spec.strip():
            raise ConfigError("allow list: empty; expected SYSID:COMPID[,SYSID:COMPID...]")
        pairs: list[tuple[int | None, int | None]] = []
        for entry in spec.split(","):
            entry = entry.strip()
            sys_text, sep, comp_text = entry.partition(":")
            if not sep:
                raise ConfigError(f"allow list: entry {entry!r} is not SYSID:COMPID")
            pairs.append((_parse_id(sys_text, "sysid", entry), _parse_id(comp_text, "compid", entry)))
        return cls(tuple(pairs))

    def permits(self, sysid: int, compid: int) -> bool:
        return any((s is None or s == sysid) and (c is None or c == compid) for s, c in self.pairs)

    def __str__(self) -> str:
        return ",".join(f"{'*' if s is None else s}:{'*' if c is None else c}" for s, c in self.pairs)


def _parse_id(text: str, what: str, entry: str) -> int | None:
    text = text.strip()
    if text == "*":
        return None
    if not text.isdigit():
        raise ConfigError(f"allow list: {what} {text!r} in entry {entry!r} is not a number or *")
    v = int(text)
    if v > 255:
        raise ConfigError(f"allow list: {what} {v} in entry {entry!r} out of range 0..255")
    return v
