"""The ground station's key store for MAVLink 2 signing, and ``gcs keys``.

    gcs keys generate --vehicle I | --vehicles N [--force]
    gcs keys list
    gcs keys show --vehicle I          (the only command that prints a secret)
    gcs keys remove --vehicle I | --all

The store is a directory (``--keys-dir``, else ``$QBALL_KEYS_DIR``, else
``~/.config/qball/keys``), mode 0700, holding one file per MAVLink system id,
``sysid-<N>.key`` (vehicle index i has system id i+1), mode 0600, containing the 32-byte
secret as 64 lowercase hex digits and a newline (``protocol.signing``). Keys come from
``os.urandom``. A vehicle gets its key with ``onboard --signing-key FILE`` or
``--signing-keys DIR`` (``gcs swarm launch --signing`` passes the directory, never the
secret, on the command line). See docs/security.md.

Which sessions sign (``--signing`` / ``--no-signing`` on the one-shot commands):

* ``--signing``: sign with the vehicle's key; it is an error (exit 2) if there is none;
* ``--no-signing``: never sign;
* neither (auto): sign when the store has the vehicle's key, unless the swarm recorded
  for this port offset (``gcs swarm launch``) was started without signing.

A signing session also accepts only correctly signed frames from the vehicle.
"""

from __future__ import annotations

import json
import os
import stat
import sys
import tempfile
from typing import Iterable, Optional

from protocol.signing import KEY_LEN, KeyFileError, encode_key, fingerprint, key_filename, key_path, load_key_file

ENV_DIR = "QBALL_KEYS_DIR"


class KeyStoreError(Exception):
    def __init__(self, msg: str, code: int = 2):
        super().__init__(msg)
        self.code = code


def default_dir() -> str:
    d = os.environ.get(ENV_DIR)
    if d:
        return d
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return os.path.join(base, "qball", "keys")


class KeyStore:
    def __init__(self, directory: Optional[str] = None):
        self.dir = os.path.abspath(directory or default_dir())

    def path(self, sysid: int) -> str:
        return key_path(self.dir, sysid)

    def _ensure_dir(self) -> None:
        if not os.path.isdir(self.dir):
            os.makedirs(self.dir, mode=0o700, exist_ok=True)
            os.chmod(self.dir, 0o700)          # makedirs' mode is subject to the umask
        elif os.stat(self.dir).st_mode & 0o077:
            print(f"gcs: warning: key store {self.dir} is accessible to group/others; "
                  f"chmod 700 {self.dir}", file=sys.stderr)

    def has(self, sysid: int) -> bool:
        return os.path.exists(self.path(sysid))

    def load(self, sysid: int) -> bytes:
        try:
            return load_key_file(self.path(sysid))
        except KeyFileError as exc:
            raise KeyStoreError(str(exc)) from None

    def generate(self, sysid: int, force: bool = False) -> tuple[bytes, bool]:
        """(key, created): a new random key, or the existing one unless ``force``."""
        if not 1 <= sysid <= 255:
            raise KeyStoreError(f"system id {sysid} out of range 1..255")
        self._ensure_dir()
        path = self.path(sysid)
        if os.path.exists(path) and not force:
            return self.load(sysid), False
        key = os.urandom(KEY_LEN)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=self.dir)   # created 0600
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, encode_key(key).encode("ascii"))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        return key, True

    def remove(self, sysid: int) -> bool:
        try:
            os.unlink(self.path(sysid))
            return True
        except FileNotFoundError:
            return False

    def sysids(self) -> list[int]:
        out = []
        try:
            names = os.listdir(self.dir)
        except FileNotFoundError:
            return []
        for name in names:
            if name.startswith("sysid-") and name.endswith(".key"):
                try:
                    sysid = int(name[6:-4])
                except ValueError:
                    continue
                if name == key_filename(sysid):
                    out.append(sysid)
        return sorted(out)

    def ensure(self, sysids: Iterable[int]) -> str:
        """Keys for every system id (generating the missing ones); returns the directory."""
        for s in sysids:
            self.generate(s)
        return self.dir


# --- which key a session uses -------------------------------------------------------------

def _recorded_signing(port_offset: int) -> Optional[bool]:
    from gcs.launcher import state_path
    try:
        with open(state_path(port_offset)) as f:
            st = json.load(f)
    except (OSError, ValueError):
        return None
    v = st.get("signing")
    return bool(v) if v is not None else None


def session_key(sysid: int, signing: Optional[bool], port_offset: int = 0,
                keys_dir: Optional[str] = None) -> Optional[bytes]:
    """The key a ground-station session with ``sysid`` signs with, or None (module doc)."""
    if signing is False:
        return None
    store = KeyStore(keys_dir)
    if signing is None:
        if not store.has(sysid) or _recorded_signing(port_offset) is False:
            return None
        return store.load(sysid)
    if not store.has(sysid):
        raise KeyStoreError(f"--signing: no key for system id {sysid} in {store.dir} "
                            f"(gcs keys generate --vehicle {sysid - 1})")
    return store.load(sysid)


# --- gcs keys ---------------------------------------------------------------------------------

def _targets(args) -> list[int]:
    if getattr(args, "all", False):
        return KeyStore(args.keys_dir).sysids()
    if getattr(args, "vehicles", None) is not None:
        if args.vehicles < 1 or args.vehicles > 255:
            raise KeyStoreError("--vehicles must be in 1..255")
        return [i + 1 for i in range(args.vehicles)]
    if args.vehicle is None:
        raise KeyStoreError(f"gcs keys {args.keys_cmd}: give --vehicle I"
                            + (" or --vehicles N" if args.keys_cmd == "generate" else "")
                            + (" or --all" if args.keys_cmd == "remove" else ""))
    if not 0 <= args.vehicle <= 254:
        raise KeyStoreError("--vehicle must be in 0..254")
    return [args.vehicle + 1]


def cmd_keys(args) -> int:
    try:
        return _cmd_keys(args)
    except KeyStoreError as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return exc.code


def _cmd_keys(args) -> int:
    store = KeyStore(args.keys_dir)
    if args.keys_cmd == "generate":
        for sysid in _targets(args):
            key, created = store.generate(sysid, force=args.force)
            what = "new key" if created else "kept existing key (--force replaces it)"
            print(f"vehicle {sysid - 1} (system id {sysid}): {what}, fingerprint {fingerprint(key)}, "
                  f"{store.path(sysid)}")
        return 0
    if args.keys_cmd == "list":
        ids = store.sysids()
        if not ids:
            print(f"no keys in {store.dir}")
            return 0
        print(f"key store {store.dir}")
        print(f"{'vehicle':>7} {'sysid':>5}  {'fingerprint':<12}  {'mode':<4}  file")
        for sysid in ids:
            path = store.path(sysid)
            mode = stat.S_IMODE(os.stat(path).st_mode)
            try:
                fp = fingerprint(store.load(sysid))
            except KeyStoreError as exc:
                fp = f"unusable: {exc}"
            print(f"{sysid - 1:>7} {sysid:>5}  {fp:<12}  {mode:04o}  {path}")
        return 0
    if args.keys_cmd == "show":
        (sysid,) = _targets(args)
        print(store.load(sysid).hex())
        return 0
    if args.keys_cmd == "remove":
        ids = _targets(args)
        removed = [s for s in ids if store.remove(s)]
        for s in removed:
            print(f"vehicle {s - 1} (system id {s}): key removed")
        if not removed:
            print(f"gcs: no such key in {store.dir}", file=sys.stderr)
            return 1
        return 0
    raise KeyStoreError(f"unknown keys command {args.keys_cmd!r}")  # pragma: no cover


def add_parser(sub) -> None:
    """``gcs keys ...`` (called by gcs.cli.build_parser)."""
    kp = sub.add_parser("keys", help="MAVLink 2 signing keys (one per vehicle)")
    ks = kp.add_subparsers(dest="keys_cmd", required=True)

    def common(p):
        p.add_argument("--keys-dir", help=f"key store (default ${ENV_DIR} or ~/.config/qball/keys)")
        p.set_defaults(func=cmd_keys)
        return p

    p = common(ks.add_parser("generate", help="new random key(s); existing keys are kept unless --force"))
    g = p.add_mutually_exclusive_group()
    g.add_argument("--vehicle", type=int, help="vehicle index (system id = index + 1)")
    g.add_argument("--vehicles", type=int, help="keys for vehicles 0..N-1")
    p.add_argument("--force", action="store_true", help="replace existing keys (vehicles need the new ones)")
    common(ks.add_parser("list", help="system ids, fingerprints and files (no secrets)"))
    p = common(ks.add_parser("show", help="print one vehicle's secret key (hex)"))
    p.add_argument("--vehicle", type=int, required=True)
    p = common(ks.add_parser("remove", help="delete key(s)"))
    g = p.add_mutually_exclusive_group()
    g.add_argument("--vehicle", type=int)
    g.add_argument("--all", action="store_true")


def add_signing_args(p, launch: bool = False) -> None:
    """``--signing / --no-signing / --keys-dir`` for commands that talk to vehicles;
    ``launch``: for commands that start the vehicles (fly, swarm launch)."""
    g = p.add_mutually_exclusive_group()
    if launch:
        g.add_argument("--signing", dest="signing", action="store_true", default=None,
                       help="MAVLink 2 signing: the vehicles get their keys from the key store (missing "
                            "ones are generated) and accept only frames signed with them")
        g.add_argument("--no-signing", dest="signing", action="store_false", help="no signing (default)")
    else:
        g.add_argument("--signing", dest="signing", action="store_true", default=None,
                       help="sign with the vehicle's key from the key store (error if there is none)")
        g.add_argument("--no-signing", dest="signing", action="store_false",
                       help="never sign (default: sign when the key store has the vehicle's key, "
                            "unless the recorded swarm runs without signing)")
    p.add_argument("--keys-dir", help=f"key store (default ${ENV_DIR} or ~/.config/qball/keys)")
