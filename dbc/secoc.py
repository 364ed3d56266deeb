"""An AUTOSAR SecOC-style profile: authenticated samples on classic CAN.

E2E (counter + CRC) catches faults, not attackers: its data ids are in the DBC. With a key,
every sample (the two command frames of an ECU cycle, the six VEH frames of a plant step,
the four SCN frames of an announcement, a PLANT_STATUS frame) is followed by one
authenticator frame (`*_AUTH` in the DBC, attribute SecOCAuthenticates) carrying the low
FRESHNESS_BITS of the sample's freshness value and a MAC: AES-CMAC-128 (the `cryptography`
package) over the authenticator's data id, the full freshness value and the 8 bytes of each
frame of the sample, truncated to MAC_BITS. A receiver (SecureInput) holds the frames of a
sample until its authenticator verifies and passes only verified frames on, so the E2E
receiver, the assemblers and the NMPC or the gate never see a value from an unauthenticated
sample; freshness must be strictly newer than the last accepted and within the DBC's
SecOCFreshnessWindow, so a replay is refused. Failures are counted by kind (AUTH_FAIL_KINDS).

Keys: `hil keygen FILE` writes a random 128-bit key (hex, mode 0600, refused inside the
repository); processes read it from `--key-file` or HIL_SECOC_KEY_FILE. A key is never
printed, logged or written to a trace. Profile off (no key) stays the default.
"""

import hmac
import itertools
import os
import secrets
import time
from collections import Counter
from pathlib import Path

import can

from dbc import e2e
from dbc.codec import ContractError, load_contract

KEY_ENV = "HIL_SECOC_KEY_FILE"      # path of the key file, handed by a starting process to its children
KEY_BYTES = 16                      # AES-128
MAC_BITS = 32                       # truncated MAC (SecOC profile 1 uses 24; 32 leaves 2^-32 per forged sample)
FRESHNESS_BITS = 20                 # freshness bits carried in the authenticator frame
FRESHNESS_MASK = (1 << FRESHNESS_BITS) - 1
AUTH_ATTRIBUTE = "SecOCAuthenticates"
WINDOW_ATTRIBUTE = "SecOCFreshnessWindow"
# mac: the MAC does not verify; stale: freshness not newer than the last accepted or beyond the window
# (replay); incomplete: an authenticator without all frames of its sample; unauthenticated: a held
# frame replaced or dropped without ever being verified; format: an authenticator with a bad DLC or CRC
AUTH_FAIL_KINDS = ("mac", "stale", "incomplete", "unauthenticated", "format")
REPO_ROOT = Path(__file__).resolve().parents[1]
HOLD_CANDIDATES = 3      # frames held per message: a forger's frames of the same sample do not push the genuine one out
MAX_TRIES = 64           # MAC checks per authenticator at most (combinations of the held candidates, newest first):
                         # 2^6, every mix of a genuine and a forged frame for each of the six VEH messages; ~1.5 ms at worst


class KeyFileError(ValueError):
    """A key file that cannot be made or read; the message says what to do."""


def keygen(path) -> Path:
    """Write a new random key to `path` (hex, 0600). Refuses an existing file and any path in the repository."""
    path = Path(path).expanduser().resolve()
    if (REPO_ROOT / ".git").exists() and path.is_relative_to(REPO_ROOT):
        raise KeyFileError(f"{path} is inside the repository; keys never go in the repo: give a path outside it, e.g. ~/.config/hil-nmpc/key")
    if path.exists():
        raise KeyFileError(f"{path} exists; remove it first or give another path (a key is never overwritten)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
    return path


def load_key(path) -> bytes:
    path = Path(path).expanduser()
    try:
        text = path.read_text().strip()
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}; make one with `hil keygen FILE`") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"key file {path} does not hold {KEY_BYTES} bytes as hex; make one with `hil keygen FILE`")
    return key


def key_from(key_file: str | None = None) -> bytes | None:
    """The key of `--key-file`, else of HIL_SECOC_KEY_FILE, else None (profile off)."""
    path = key_file or os.environ.get(KEY_ENV)
    return load_key(path) if path else None


_PROCESS_KEY = None


def configure(key: bytes | None) -> None:
    """Turn the profile on (a key) or off (None) for this process: every Packer made afterwards signs,
    the ECU's and the plant's inputs verify."""
    global _PROCESS_KEY
    _PROCESS_KEY = key


def process_key() -> bytes | None:
    return _PROCESS_KEY


def groups(contract=None) -> dict:
    """{authenticator message: (authenticated messages...)} from the DBC, layouts checked."""
    contract = contract or load_contract()
    out = {}
    for spec in contract.specs.values():
        attrs = spec.db_message.dbc.attributes if spec.db_message.dbc else {}
        if AUTH_ATTRIBUTE not in attrs or not attrs[AUTH_ATTRIBUTE].value:
            continue
        names = tuple(n.strip() for n in attrs[AUTH_ATTRIBUTE].value.split(","))
        fv, mac = spec.db_message.get_signal_by_name("freshness"), spec.db_message.get_signal_by_name("mac")
        if (fv.start, fv.length, mac.start, mac.length) != (0, FRESHNESS_BITS, FRESHNESS_BITS, MAC_BITS) or spec.data_id is None:
            raise ContractError(f"{spec.name}: an authenticator needs freshness 0|{FRESHNESS_BITS}, mac {FRESHNESS_BITS}|{MAC_BITS} and E2E")
        missing = [n for n in names if n not in contract.specs]
        if missing:
            raise ContractError(f"{spec.name}: {AUTH_ATTRIBUTE} names unknown messages {missing}")
        out[spec.name] = names
    return out


def freshness_window(contract=None) -> int:
    contract = contract or load_contract()
    attrs = contract.db.dbc.attributes if contract.db.dbc else {}
    return int(attrs[WINDOW_ATTRIBUTE].value) if WINDOW_ATTRIBUTE in attrs else 1 << 16


class _Mac:
    def __init__(self, key: bytes):
        from cryptography.hazmat.primitives.ciphers import algorithms  # only with the profile on: off costs no import
        from cryptography.hazmat.primitives.cmac import CMAC
        if len(key) != KEY_BYTES:
            raise KeyFileError(f"a key has {KEY_BYTES} bytes, not {len(key)}")
        self._algorithm = algorithms.AES(key)
        self._cmac = CMAC

    def truncated(self, data_id: int, freshness: int, payloads) -> int:
        c = self._cmac(self._algorithm)
        c.update(data_id.to_bytes(2, "little") + freshness.to_bytes(8, "big") + b"".join(bytes(p) for p in payloads))
        return int.from_bytes(c.finalize()[:MAC_BITS // 8], "big")


class Signer:
    """Sender side: the authenticator frame of one sample."""

    def __init__(self, key: bytes, contract=None):
        self.contract = contract or load_contract()
        self.groups = groups(self.contract)
        self._mac = _Mac(key)
        self._own = {}           # authenticator -> last freshness, for groups without a counter of their own

    def auth_frame(self, auth_name: str, frames, freshness: int | None = None) -> can.Message:
        """`frames` in the order of the group; `freshness` the sample's full freshness value (None: this
        signer's own count, for PLANT_STATUS). The alive counter is the sample's."""
        if freshness is None:
            freshness = self._own.get(auth_name, -1) + 1
        self._own[auth_name] = freshness
        spec = self.contract.spec(auth_name)
        mac = self._mac.truncated(spec.data_id, freshness, (f.data for f in frames))
        counter = frames[0].data[6] >> 4
        raw = bytearray(((freshness & FRESHNESS_MASK) | (mac << FRESHNESS_BITS) | (counter << 52)).to_bytes(8, "little"))
        e2e.protect(spec.data_id, raw)
        return can.Message(arbitration_id=spec.frame_id, data=raw, is_extended_id=False)

    def sign(self, auth_name: str, frames, freshness: int | None = None) -> list:
        return list(frames) + [self.auth_frame(auth_name, frames, freshness)]


class SecureInput:
    """Receiver side, in front of the E2E receiver: frames of the groups in `verify` are held (the
    latest HOLD_CANDIDATES per message) until their authenticator verifies, then passed on in group order; other
    frames pass at once. A forged frame therefore never moves the E2E receiver's counters either,
    so a forger cannot lock the genuine stream out by counter pre-emption."""

    def __init__(self, key: bytes, verify: tuple | None = None, contract=None):
        self.contract = contract or load_contract()
        all_groups = groups(self.contract)
        self.groups = {a: all_groups[a] for a in (verify or all_groups)}
        self.window = freshness_window(self.contract)
        self._mac = _Mac(key)
        self._member = {self.contract.spec(n).frame_id: (a, n) for a, names in self.groups.items() for n in names}
        self._auth_ids = {self.contract.spec(a).frame_id: a for a in self.groups}
        self._data_ids = {n: self.contract.spec(n).data_id for names in self.groups.values() for n in names}
        self._held = {a: {} for a in self.groups}     # authenticator -> {message: [frames, newest last]}
        self._last = {a: None for a in self.groups}    # last accepted full freshness
        self.failures = Counter({k: 0 for k in AUTH_FAIL_KINDS})
        self.verified = Counter()
        self.gaps = Counter()

    def feed(self, frame: can.Message) -> list:
        """The frames to pass on (verified samples, unrelated frames), in order."""
        fid = frame.arbitration_id
        if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
            return [frame]
        member = self._member.get(fid)
        if member is not None:
            auth, name = member
            if len(frame.data) != 8 or not e2e.check(self._data_ids[name], frame.data):
                return [frame]      # the E2E receiver refuses and counts it; held, it would void the genuine sample
            held = self._held[auth].setdefault(name, [])
            held.append(frame)
            if len(held) > HOLD_CANDIDATES:
                del held[0]
                self.failures["unauthenticated"] += 1
            return []
        auth = self._auth_ids.get(fid)
        if auth is None:
            return [frame]
        return self._verify(auth, bytes(frame.data))

    def _verify(self, auth: str, data: bytes) -> list:
        spec = self.contract.spec(auth)
        if len(data) != 8 or not e2e.check(spec.data_id, data):
            self.failures["format"] += 1
            return []
        word = int.from_bytes(data, "little")
        fv_low, mac, counter = word & FRESHNESS_MASK, (word >> FRESHNESS_BITS) & ((1 << MAC_BITS) - 1), data[6] >> 4
        held = self._held[auth]
        candidates = [[f for f in reversed(held.get(n, ())) if f.data[6] >> 4 == counter] for n in self.groups[auth]]
        if not all(candidates):
            self.failures["incomplete"] += 1
            return []
        last = self._last[auth]
        if last is None:
            freshness = fv_low
        else:
            delta = (fv_low - last) & FRESHNESS_MASK
            if delta == 0 or delta > self.window:
                self.failures["stale"] += 1
                return []
            freshness = last + delta
        given = mac.to_bytes(4, "big")
        # the newest frame of each message first; a forger's frames interleaved with the genuine ones
        # (same counter) leave the genuine sample among the first MAX_TRIES combinations (one in 716 was lost at 16)
        for frames in itertools.islice(itertools.product(*candidates), MAX_TRIES):
            expected = self._mac.truncated(spec.data_id, freshness, (f.data for f in frames))
            if hmac.compare_digest(expected.to_bytes(4, "big"), given):
                break
        else:
            self.failures["mac"] += 1
            return []
        self.failures["unauthenticated"] += sum(len(v) for v in held.values()) - len(frames)
        if last is not None:
            self.gaps[auth] += freshness - last - 1       # genuine samples that never verified here
        self._last[auth] = freshness
        self.verified[auth] += 1
        held.clear()
        return list(frames)

    @property
    def failures_total(self) -> int:
        return sum(self.failures.values())

    def stats(self) -> dict:
        return {"verified": dict(self.verified), "failures": dict(self.failures), "failures_total": self.failures_total,
                "freshness_gaps": dict(self.gaps),
                "last_freshness": dict(self._last)}


def process_input(verify: tuple) -> SecureInput | None:
    """The verifying filter of this process's inputs when the profile is on, else None."""
    return SecureInput(_PROCESS_KEY, verify) if _PROCESS_KEY is not None else None


def receive_loop(bus, secure: SecureInput | None, handle, stopped, clock=time.monotonic, timeout_s: float = 0.1) -> None:
    """A process's receive loop until `stopped()`: each frame to `handle(frame, reception time)`; with the
    profile on (`secure`), only the frames of verified samples, released when their authenticator came."""
    recv = bus.recv
    while not stopped():
        frame = recv(timeout_s)
        if frame is None:
            continue
        now = clock()
        for passed in (secure.feed(frame) if secure is not None else (frame,)):
            handle(passed, now)


def process_signer() -> Signer | None:
    return Signer(_PROCESS_KEY) if _PROCESS_KEY is not None else None
