"""The server's initial noise, reproduced bit for bit: ``z = server_noise(seed, N, D)``.

abp-server draws z ~ N(0, I) for a request with seed s as ``rand_chacha::ChaCha8Rng::seed_from_u64(s)``
and N x D samples of ``rand_distr::StandardNormal`` cast to f32, row-major (server/src/sampler.rs,
``fill_noise``). This module implements the same pieces (rand_core 0.9 ``seed_from_u64`` with its PCG32
expansion, the ChaCha8 block function with a 64-bit block counter and zero stream, rand_core's
``BlockRng::next_u64``, rand 0.9's float conversions, and rand_distr 0.5's ziggurat with its tables), so a
PyTorch sampler fed ``server_noise(s, ...)`` must give the control points the server answers for seed s.
The tests pin the output against values printed by the Rust crates.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from ._ziggurat_tables import ZIG_NORM_F, ZIG_NORM_R, ZIG_NORM_X

_MASK32 = 0xFFFF_FFFF
_MASK64 = 0xFFFF_FFFF_FFFF_FFFF
#: "expand 32-byte k", the ChaCha constants.
_SIGMA = (0x6170_7865, 0x3320_646E, 0x7962_2D32, 0x6B20_6574)
#: ChaCha8: 8 rounds = 4 double rounds.
_DOUBLE_ROUNDS = 4
#: rand_chacha buffers 4 blocks of 16 words.
_BUFFER_WORDS = 64
#: PCG32 constants of rand_core's ``seed_from_u64``.
_PCG_MUL = 6364136223846793005
_PCG_INC = 11634580027462260723
_F64_EPSILON = 2.0**-52


def _rotl(v: int, n: int) -> int:
    return ((v << n) & _MASK32) | (v >> (32 - n))


def _quarter(x: list[int], a: int, b: int, c: int, d: int) -> None:
    x[a] = (x[a] + x[b]) & _MASK32
    x[d] = _rotl(x[d] ^ x[a], 16)
    x[c] = (x[c] + x[d]) & _MASK32
    x[b] = _rotl(x[b] ^ x[c], 12)
    x[a] = (x[a] + x[b]) & _MASK32
    x[d] = _rotl(x[d] ^ x[a], 8)
    x[c] = (x[c] + x[d]) & _MASK32
    x[b] = _rotl(x[b] ^ x[c], 7)


def seed_from_u64(state: int) -> bytes:
    """The 32-byte seed rand_core 0.9's ``SeedableRng::seed_from_u64`` makes from a u64 (PCG32 words)."""
    state &= _MASK64
    out = bytearray()
    for _ in range(8):
        state = (state * _PCG_MUL + _PCG_INC) & _MASK64
        xorshifted = (((state >> 18) ^ state) >> 27) & _MASK32
        rot = state >> 59
        word = ((xorshifted >> rot) | (xorshifted << ((32 - rot) & 31))) & _MASK32
        out += struct.pack("<I", word)
    return bytes(out)


class ChaCha8Rng:
    """``rand_chacha::ChaCha8Rng`` (stream 0): the ChaCha8 keystream as u32 words, consumed like rand_core's
    ``BlockRng`` (u64 = two consecutive words, low word first)."""

    def __init__(self, seed: bytes) -> None:
        if len(seed) != 32:
            raise ValueError(f"ChaCha8 needs a 32-byte seed, got {len(seed)}")
        self._key = struct.unpack("<8I", seed)
        self._block = 0
        self._buffer: list[int] = []
        self._index = _BUFFER_WORDS

    @staticmethod
    def seed_from_u64(seed: int) -> "ChaCha8Rng":
        """The generator the server makes for a request seed."""
        return ChaCha8Rng(seed_from_u64(seed))

    def _block_words(self, counter: int) -> list[int]:
        state = [*_SIGMA, *self._key, counter & _MASK32, counter >> 32, 0, 0]
        x = list(state)
        for _ in range(_DOUBLE_ROUNDS):
            _quarter(x, 0, 4, 8, 12)
            _quarter(x, 1, 5, 9, 13)
            _quarter(x, 2, 6, 10, 14)
            _quarter(x, 3, 7, 11, 15)
            _quarter(x, 0, 5, 10, 15)
            _quarter(x, 1, 6, 11, 12)
            _quarter(x, 2, 7, 8, 13)
            _quarter(x, 3, 4, 9, 14)
        return [(a + b) & _MASK32 for a, b in zip(x, state)]

    def _refill(self) -> None:
        self._buffer = []
        for i in range(_BUFFER_WORDS // 16):
            self._buffer += self._block_words((self._block + i) & _MASK64)
        self._block = (self._block + _BUFFER_WORDS // 16) & _MASK64
        self._index = 0

    def next_u32(self) -> int:
        """The next keystream word."""
        if self._index >= _BUFFER_WORDS:
            self._refill()
        word = self._buffer[self._index]
        self._index += 1
        return word

    def next_u64(self) -> int:
        """Two consecutive words, the first as the low half (also across a buffer refill)."""
        low = self.next_u32()
        return low | (self.next_u32() << 32)


def _float_with_exponent(fraction: int, exponent: int) -> float:
    """rand's ``into_float_with_exponent``: the 52 fraction bits under a fixed f64 exponent."""
    return struct.unpack("<d", struct.pack("<Q", fraction | ((1023 + exponent) << 52)))[0]


def _uniform01(rng: ChaCha8Rng) -> float:
    """rand 0.9 ``StandardUniform`` f64 in [0, 1): the top 53 bits times 2^-53."""
    return (rng.next_u64() >> 11) * (1.0 / (1 << 53))


def _open01(rng: ChaCha8Rng) -> float:
    """rand 0.9 ``Open01`` f64 in (0, 1)."""
    return _float_with_exponent(rng.next_u64() >> 12, 0) - (1.0 - _F64_EPSILON / 2.0)


def standard_normal(rng: ChaCha8Rng) -> float:
    """One ``rand_distr::StandardNormal`` f64 sample (ziggurat, 256 boxes, symmetric)."""
    while True:
        bits = rng.next_u64()
        i = bits & 0xFF
        u = _float_with_exponent(bits >> 12, 1) - 3.0
        x = u * ZIG_NORM_X[i]
        if abs(x) < ZIG_NORM_X[i + 1]:
            return x
        if i == 0:
            tail_x, tail_y = 1.0, 0.0
            while -2.0 * tail_y < tail_x * tail_x:
                tail_x = math.log(_open01(rng)) / ZIG_NORM_R
                tail_y = math.log(_open01(rng))
            return tail_x - ZIG_NORM_R if u < 0.0 else ZIG_NORM_R - tail_x
        if ZIG_NORM_F[i + 1] + (ZIG_NORM_F[i] - ZIG_NORM_F[i + 1]) * _uniform01(rng) < math.exp(-x * x / 2.0):
            return x


def server_noise(seed: int, num_control_points: int, action_dim: int) -> np.ndarray:
    """The server's z for a request seed: [N, D] float32, row-major draws (``fill_noise``)."""
    if not 0 <= seed <= _MASK64:
        raise ValueError(f"seed must be a u64, got {seed}")
    rng = ChaCha8Rng.seed_from_u64(seed)
    values = [standard_normal(rng) for _ in range(num_control_points * action_dim)]
    return np.asarray(values, dtype=np.float64).astype(np.float32).reshape(num_control_points, action_dim)
