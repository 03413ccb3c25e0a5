//! Seeds of an episode's parts: one episode seed, one stream per part (the block's start, the arm's
//! noise, the expert's action noise, the evaluation's requests), each drawn independently and
//! reproducibly. Its own module so that the episode and the expert, which both draw from it, do not
//! import each other.

/// SplitMix64 of `seed` and `stream`: independent, reproducible seeds for the parts of an episode.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(stream.wrapping_mul(0xD1B5_4A32_D192_ED03))
        .wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
