"""The lab's command key: an Ed25519 pair whose private half only the lab holds.

Why: START and STOP steer the whole swarm, and every robot holds the swarm key
(it must, to tag its state frames), so a command that the swarm key authenticates
is one any robot can make.  Commands are therefore *signed* with the lab key
(Ed25519, through the ``cryptography`` package); a robot holds only the public
half and can check a command but never make one.

Files (``marabunta keygen --lab lab.key``):

- ``lab.key``: the private key, PEM (PKCS#8), mode 0600, on the lab laptop only
  (named by the fleet inventory's ``swarm.lab_key``).  One that its group or
  others can read is refused, as for the swarm key.
- ``lab.pub``: one line, the public key as base64 of its 32 raw bytes; the same
  text goes into each robot's config as ``swarm.lab_public_key``.
"""

from __future__ import annotations

import base64
import binascii
import logging
import os
from pathlib import Path
from typing import Any

from marabunta import files
from marabunta.comms.keys import _check_private, write_file
from marabunta.errors import DependencyError, UserError

log = logging.getLogger(__name__)

PUBLIC_KEY_SIZE = 32
SIGNATURE_SIZE = 64
MAX_LAB_KEY_FILE_BYTES = 4096
"""A PEM Ed25519 key is 119 bytes; anything much larger is not one."""


def _ed25519() -> Any:
    try:
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as err:  # pragma: no cover - a broken install
        raise DependencyError(
            "the lab's signed commands need the 'cryptography' package (pip install cryptography)"
        ) from err
    return ed25519


def parse_public_key(text: object) -> bytes:
    """The 32 raw bytes of a base64 public key (``swarm.lab_public_key``, ``lab.pub``).

    Raises :class:`ValueError` with a short phrase (for a config error message).
    """
    if not isinstance(text, str):
        raise ValueError(f"must be the base64 text of lab.pub, got {type(text).__name__}")
    compact = "".join(text.split())
    try:
        raw = base64.b64decode(compact, validate=True)
    except (binascii.Error, ValueError):
        raise ValueError("is not base64 (copy the line of lab.pub)") from None
    if len(raw) != PUBLIC_KEY_SIZE:
        raise ValueError(
            f"must be {PUBLIC_KEY_SIZE} bytes of base64 (the line of lab.pub), got {len(raw)} bytes"
        )
    return raw


def public_text(raw: bytes) -> str:
    """The base64 line of a public key, as in ``lab.pub`` and ``swarm.lab_public_key``."""
    return base64.b64encode(bytes(raw)).decode("ascii")


class LabVerifier:
    """Checks Ed25519 signatures of the lab's public key (what a robot holds)."""

    def __init__(self, public_key: bytes) -> None:
        if len(public_key) != PUBLIC_KEY_SIZE:
            raise ValueError(f"an Ed25519 public key is {PUBLIC_KEY_SIZE} bytes")
        self.raw = bytes(public_key)
        self._key = _ed25519().Ed25519PublicKey.from_public_bytes(self.raw)
        from cryptography.exceptions import InvalidSignature

        self._invalid = InvalidSignature

    def verify(self, signature: bytes, data: bytes) -> bool:
        """Whether ``signature`` is the lab's over ``data``."""
        try:
            self._key.verify(bytes(signature), bytes(data))
        except self._invalid:
            return False
        return True


class LabSigner:
    """Signs with the lab's private key (what only the lab laptop holds)."""

    def __init__(self, private_key: Any) -> None:
        self._key = private_key
        from cryptography.hazmat.primitives import serialization as ser

        self.public_key = private_key.public_key().public_bytes(
            ser.Encoding.Raw, ser.PublicFormat.Raw
        )

    @classmethod
    def generate(cls) -> LabSigner:
        """A fresh random key pair (tests, the mock swarm)."""
        return cls(_ed25519().Ed25519PrivateKey.generate())

    @property
    def public_text(self) -> str:
        return public_text(self.public_key)

    def sign(self, data: bytes) -> bytes:
        return bytes(self._key.sign(bytes(data)))

    def verifier(self) -> LabVerifier:
        return LabVerifier(self.public_key)

    def pem(self) -> bytes:
        from cryptography.hazmat.primitives import serialization as ser

        return bytes(
            self._key.private_bytes(ser.Encoding.PEM, ser.PrivateFormat.PKCS8, ser.NoEncryption())
        )


def public_path(path: str | os.PathLike[str]) -> Path:
    """``lab.key`` -> ``lab.pub``; any other name gets ``.pub`` appended."""
    p = Path(path)
    return p.with_suffix(".pub") if p.suffix == ".key" else p.with_name(p.name + ".pub")


def generate_lab_key(path: str | os.PathLike[str], *, overwrite: bool = False) -> LabSigner:
    """Write a new lab key pair: ``path`` (private, 0600) and :func:`public_path` (0644)."""
    target, pub = Path(path), public_path(path)
    if not overwrite:
        for p in (target, pub):
            if os.path.lexists(p):
                raise UserError(f"{p}: file exists; refusing to overwrite it")
    signer = LabSigner.generate()
    write_file(target, signer.pem(), overwrite=overwrite, mode=0o600)
    write_file(pub, (signer.public_text + "\n").encode("ascii"), overwrite=True, mode=0o644)
    log.info("wrote a new lab key to %s (public half %s)", target, pub)
    return signer


def load_lab_key(path: str | os.PathLike[str]) -> LabSigner:
    """The lab's private key in ``path``; :class:`UserError` ``"<path>: ..."`` if unusable."""
    try:
        found = files.read_small_file(path, MAX_LAB_KEY_FILE_BYTES)
    except files.FileProblem as err:
        if str(err) == "not found":
            raise UserError(
                f"{path}: lab key not found; create one with: marabunta keygen --lab {path}"
            ) from None
        raise UserError(f"{path}: cannot use the lab key: it {err}") from None
    _check_private(path, found.mode, "a lab key")
    ed = _ed25519()
    from cryptography.hazmat.primitives import serialization as ser

    try:
        key = ser.load_pem_private_key(found.data, password=None)
    except (ValueError, TypeError):
        raise UserError(
            f"{path}: not an unencrypted PEM private key (marabunta keygen --lab writes one)"
        ) from None
    except Exception as err:  # the library's own errors for odd PEM input
        raise UserError(f"{path}: not a usable private key ({type(err).__name__})") from None
    if not isinstance(key, ed.Ed25519PrivateKey):
        raise UserError(f"{path}: not an Ed25519 key (marabunta keygen --lab writes one)")
    return LabSigner(key)


def load_public_key(path: str | os.PathLike[str]) -> bytes:
    """The public half from ``lab.pub`` (its base64 line) or from the private ``lab.key``."""
    try:
        found = files.read_small_file(path, MAX_LAB_KEY_FILE_BYTES)
    except files.FileProblem as err:
        raise UserError(f"{path}: cannot use the lab key: it {err}") from None
    if b"PRIVATE KEY" in found.data:
        return load_lab_key(path).public_key
    try:
        return parse_public_key(found.data.decode("ascii"))
    except (UnicodeDecodeError, ValueError) as err:
        raise UserError(f"{path}: not a lab public key: {err}") from None


__all__ = [
    "PUBLIC_KEY_SIZE",
    "SIGNATURE_SIZE",
    "LabSigner",
    "LabVerifier",
    "generate_lab_key",
    "load_lab_key",
    "load_public_key",
    "parse_public_key",
    "public_path",
    "public_text",
]
