"""The Python copy of abp-server's noise generator against values printed by the Rust crates."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from abp_train.noise import ChaCha8Rng, seed_from_u64, server_noise, standard_normal

from conftest import FIXTURES

GOLDEN = json.loads((FIXTURES / "server_noise.json").read_text())


def test_chacha8_keystream_words_and_u64s() -> None:
    rng = ChaCha8Rng.seed_from_u64(0)
    assert [rng.next_u32() for _ in range(4)] == GOLDEN["words_seed0"]
    rng = ChaCha8Rng.seed_from_u64(42)
    # 40 u64s = 80 words: crosses the 64-word buffer refill.
    assert [rng.next_u64() for _ in range(40)] == [int(x) for x in GOLDEN["u64_seed42"]]


@pytest.mark.parametrize("seed", sorted(GOLDEN["seeds"], key=int))
def test_server_noise_is_bit_identical(seed: str) -> None:
    z = server_noise(int(seed), 8, 7)
    assert z.shape == (8, 7) and z.dtype == np.float32
    assert z.reshape(-1).view(np.uint32).tolist() == GOLDEN["seeds"][seed]


def test_long_stream_with_tail_samples_is_bit_identical() -> None:
    rng = ChaCha8Rng.seed_from_u64(GOLDEN["long_seed"])
    bits = [struct.unpack("<Q", struct.pack("<d", standard_normal(rng)))[0] for _ in range(GOLDEN["long_count"])]
    checksum = 0
    for b in bits:
        checksum = (checksum * 1099511628211 + b) & 0xFFFF_FFFF_FFFF_FFFF
    assert checksum == int(GOLDEN["long_checksum"])
    assert bits[-10:] == [int(x) for x in GOLDEN["long_last_f64_bits"]]
    values = np.array([struct.unpack("<d", struct.pack("<Q", b))[0] for b in bits])
    assert int((np.abs(values) > 3.654152885361008796).sum()) == GOLDEN["long_tail_count"] > 0  # tail branch ran
    assert abs(values.mean()) < 0.03 and abs(values.std() - 1.0) < 0.02


def test_seed_expansion_and_bounds() -> None:
    assert len(seed_from_u64(0)) == 32
    assert seed_from_u64(1) != seed_from_u64(2)
    with pytest.raises(ValueError, match="u64"):
        server_noise(-1, 8, 7)
    with pytest.raises(ValueError, match="32-byte"):
        ChaCha8Rng(b"short")
