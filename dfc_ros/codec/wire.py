"""The wire payload: the 8 codeword indices of one message, bit-packed.

A message quantized with ``v`` bits per feature carries 8 indices of v bits each = 8 v bits =
exactly v bytes, most significant bit first, feature 0 first. ``v = 0`` (no transmission) is
the empty payload. This module is the only place that packs or unpacks payloads.

The action baselines (``agents/observer.py: ActionObserver``) send the robot's action instead:
``ACTION_BITS`` = 1 bit (0 = push left, 1 = push right), which on the wire fills one byte
(MSB first, as codeword indices: right = 0x80, left = 0x00).
"""

from __future__ import annotations

import numpy as np

from dfc_ros.codec.vqvae import MAX_BITS, N_FEATURES


class PayloadError(ValueError):
    """A payload that does not match its declared codebook bits."""


def pack(indices: np.ndarray, bits: int) -> bytes:
    """``N_FEATURES`` indices in ``[0, 2**bits)`` -> ``bits`` bytes."""
    if not 0 <= bits <= MAX_BITS:
        raise PayloadError(f"codebook bits {bits} outside 0..{MAX_BITS}")
    if bits == 0:
        return b""
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.shape[0] != N_FEATURES:
        raise PayloadError(f"expected {N_FEATURES} indices, got {idx.shape[0]}")
    if idx.min() < 0 or idx.max() >= (1 << bits):
        raise PayloadError(f"index out of range for {bits}-bit codebook")
    # (F, 8) bit matrix of each index as a byte, keep the low `bits` columns, MSB first.
    bit_matrix = np.unpackbits(idx.astype(np.uint8)[:, None], axis=1)[:, 8 - bits :]
    return np.packbits(bit_matrix.reshape(-1)).tobytes()


def unpack(payload: bytes, bits: int) -> np.ndarray:
    """``bits`` bytes -> ``N_FEATURES`` int64 indices. Raises ``PayloadError`` on a mismatch."""
    if not 0 <= bits <= MAX_BITS:
        raise PayloadError(f"codebook bits {bits} outside 0..{MAX_BITS}")
    if len(payload) != bits:
        raise PayloadError(f"payload has {len(payload)} bytes, {bits}-bit codebook needs {bits}")
    if bits == 0:
        return np.zeros(0, dtype=np.int64)
    bit_stream = np.unpackbits(np.frombuffer(payload, dtype=np.uint8))
    bit_matrix = bit_stream.reshape(N_FEATURES, bits)
    weights = 1 << np.arange(bits - 1, -1, -1)
    return bit_matrix.astype(np.int64) @ weights


ACTION_BITS = 1  # an action message's payload bits: {left, right}


def pack_action(action: int) -> bytes:
    """An action 0 / 1 -> its one-byte payload (the bit MSB first, zero padded)."""
    if action not in (0, 1):
        raise PayloadError(f"action must be 0 or 1, got {action}")
    return np.packbits(np.array([action], np.uint8)).tobytes()


def unpack_action(payload: bytes) -> int:
    """A one-byte action payload -> the action. Raises ``PayloadError`` on a mismatch."""
    if len(payload) != 1 or payload[0] & 0x7F:
        raise PayloadError(f"an action payload is one byte 0x00 or 0x80, got {payload.hex() or 'nothing'}")
    return payload[0] >> 7


def payload_bits(bits: int) -> int:
    """The paper's message length: F x v bits."""
    return N_FEATURES * bits
