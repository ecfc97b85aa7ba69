"""The wire payload: the 8 codeword indices of one message, bit-packed.

A message quantized with ``v`` bits per feature carries 8 indices of v bits each = 8 v bits =
exactly v bytes, most significant bit first, feature 0 first. ``v = 0`` (no transmission) is
the empty payload. This module is the only place that packs or unpacks payloads.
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


def payload_bits(bits: int) -> int:
    """The paper's message length: F x v bits."""
    return N_FEATURES * bits
