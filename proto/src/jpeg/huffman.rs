//! The two primitives of JPEG's entropy-coded data: a bit reader that undoes byte stuffing, and a
//! Huffman table built from a DHT segment that decodes one symbol from it.

/// Why reading the entropy-coded data failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum BitError {
    /// The data ended before the code or the bits being read.
    Short,
    /// The bits match no code of the table, or a decoded value is out of range.
    BadCode,
}

/// Reads bits, most significant first, from one restart interval of entropy-coded data.
///
/// The slice must end before the marker that closes the interval, so every `0xFF` in it is followed
/// by a stuffed `0x00`, which is skipped.
pub(super) struct BitReader<'a> {
    data: &'a [u8],
    pos: usize,
    /// Buffered bits, left aligned.
    acc: u64,
    /// How many bits of `acc` are valid.
    nbits: u32,
}

impl<'a> BitReader<'a> {
    /// A reader over one interval's bytes.
    pub(super) fn new(data: &'a [u8]) -> Self {
        Self {
            data,
            pos: 0,
            acc: 0,
            nbits: 0,
        }
    }

    fn fill(&mut self) {
        // Fast path: eight bytes at once when none of them is 0xFF (no stuffing to undo).
        if let Some(chunk) = self.data.get(self.pos..self.pos + 8) {
            let mut word = [0u8; 8];
            word.copy_from_slice(chunk);
            let word = u64::from_be_bytes(word);
            let inverted = !word;
            let has_ff =
                inverted.wrapping_sub(0x0101_0101_0101_0101) & !inverted & 0x8080_8080_8080_8080
                    != 0;
            if !has_ff {
                let take = (64 - self.nbits) / 8; // whole bytes that fit
                if take > 0 {
                    let taken = if take == 8 {
                        word
                    } else {
                        word >> (64 - 8 * take)
                    };
                    let shift = 64 - self.nbits - 8 * take;
                    self.acc |= taken << shift;
                    self.nbits += 8 * take;
                    self.pos += take as usize;
                }
                return;
            }
        }
        while self.nbits <= 56 {
            let Some(&byte) = self.data.get(self.pos) else {
                return;
            };
            // A stuffed 0xFF 0x00 is one data byte 0xFF.
            self.pos += if byte == 0xFF { 2 } else { 1 };
            self.acc |= u64::from(byte) << (56 - self.nbits);
            self.nbits += 8;
        }
    }

    /// The next 16 bits without consuming them; past the end of the data they read as 1s, which
    /// only an over-long code can match (it is then refused by [`Self::consume`]).
    fn peek16(&mut self) -> u32 {
        if self.nbits < 16 {
            self.fill();
        }
        // Lossless: the top 16 bits of a u64.
        let mut bits = (self.acc >> 48) as u32;
        if self.nbits < 16 {
            bits |= (1u32 << (16 - self.nbits)) - 1;
        }
        bits
    }

    /// Drops `n` (at most 32) bits.
    fn consume(&mut self, n: u32) -> Result<(), BitError> {
        if n > self.nbits {
            self.fill();
            if n > self.nbits {
                return Err(BitError::Short);
            }
        }
        self.acc = if n == 64 { 0 } else { self.acc << n };
        self.nbits -= n;
        Ok(())
    }

    /// Reads `n` (at most 16) bits as an unsigned number.
    pub(super) fn bits(&mut self, n: u32) -> Result<u32, BitError> {
        if n == 0 {
            return Ok(0);
        }
        let value = self.peek16() >> (16 - n);
        self.consume(n)?;
        Ok(value)
    }

    /// Skips `n` (at most 16) bits.
    pub(super) fn skip(&mut self, n: u32) -> Result<(), BitError> {
        self.consume(n)
    }

    /// How many bits are left (at most 64 are counted).
    fn available(&mut self) -> u32 {
        self.fill();
        self.nbits
    }

    /// Whether what is left is at most the padding of the last byte (fewer than 8 bits).
    pub(super) fn at_end(&mut self) -> bool {
        self.fill();
        self.pos >= self.data.len() && self.nbits < 8
    }
}

/// Longest Huffman code JPEG allows, in bits.
const MAX_CODE_BITS: usize = 16;
/// Codes up to this length are decoded by one table look-up.
const FAST_BITS: u32 = 10;

/// A Huffman table of a DHT segment.
#[derive(Clone)]
pub(super) struct Huffman {
    /// For each `FAST_BITS`-bit prefix: (code length, value), length 0 when the code is longer.
    fast: [(u8, u8); 1 << FAST_BITS],
    /// Largest code of each length (index = length), -1 when there is none.
    max_code: [i32; MAX_CODE_BITS + 1],
    /// Index into `values` of the first code of each length, minus that code.
    offset: [i32; MAX_CODE_BITS + 1],
    values: Vec<u8>,
}

impl std::fmt::Debug for Huffman {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Huffman")
            .field("values", &self.values.len())
            .finish_non_exhaustive()
    }
}

impl Huffman {
    /// A table from a DHT entry's 16 code counts and its values.
    ///
    /// # Errors
    /// A static reason when the counts describe more codes than fit in their lengths.
    pub(super) fn new(counts: &[u8; 16], values: &[u8]) -> Result<Self, &'static str> {
        let total: usize = counts.iter().map(|&c| usize::from(c)).sum();
        if total != values.len() || total > 256 {
            return Err("code counts do not match the values");
        }
        let mut table = Self {
            fast: [(0, 0); 1 << FAST_BITS],
            max_code: [-1; MAX_CODE_BITS + 1],
            offset: [0; MAX_CODE_BITS + 1],
            values: values.to_vec(),
        };
        let mut code: i32 = 0;
        let mut index: i32 = 0;
        for len in 1..=MAX_CODE_BITS {
            let count = i32::from(counts[len - 1]);
            table.offset[len] = index - code;
            if code + count > (1 << len) {
                return Err("more codes than fit in their lengths");
            }
            for _ in 0..count {
                if len as u32 <= FAST_BITS {
                    let spare = FAST_BITS - len as u32;
                    let first = (code as usize) << spare;
                    let value = values[index as usize];
                    for slot in &mut table.fast[first..first + (1 << spare)] {
                        *slot = (len as u8, value);
                    }
                }
                code += 1;
                index += 1;
            }
            if count > 0 {
                table.max_code[len] = code - 1;
            }
            code <<= 1;
        }
        Ok(table)
    }

    /// Decodes one symbol and skips the `extra(symbol)` bits that follow it (at most 16), in one step
    /// when the code is short (the common case).
    #[inline]
    pub(super) fn decode_skip(
        &self,
        bits: &mut BitReader<'_>,
        extra: impl Fn(u8) -> u32,
    ) -> Result<u8, BitError> {
        let peek = bits.peek16();
        let (len, value) = self.fast[(peek >> (16 - FAST_BITS)) as usize];
        if len > 0 {
            bits.consume(u32::from(len) + extra(value))?;
            return Ok(value);
        }
        let value = self.decode(bits)?;
        bits.skip(extra(value))?;
        Ok(value)
    }

    /// Decodes one symbol; bits that match no code are [`BitError::Short`] when they run past the
    /// end of the data (the last byte's padding 1s lead into no code), [`BitError::BadCode`] otherwise.
    pub(super) fn decode(&self, bits: &mut BitReader<'_>) -> Result<u8, BitError> {
        let peek = bits.peek16();
        let (len, value) = self.fast[(peek >> (16 - FAST_BITS)) as usize];
        if len > 0 {
            bits.consume(u32::from(len))?;
            return Ok(value);
        }
        for len in (FAST_BITS as usize + 1)..=MAX_CODE_BITS {
            // Lossless: at most 16 bits.
            let code = (peek >> (MAX_CODE_BITS - len)) as i32;
            if code <= self.max_code[len] {
                bits.consume(len as u32)?;
                let index =
                    usize::try_from(code + self.offset[len]).map_err(|_| BitError::BadCode)?;
                return self.values.get(index).copied().ok_or(BitError::BadCode);
            }
        }
        if bits.available() < MAX_CODE_BITS as u32 {
            Err(BitError::Short)
        } else {
            Err(BitError::BadCode)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stuffed_bytes_and_codes_decode_as_written() {
        // Codes: 'a' = 0, 'b' = 10, 'c' = 11 (counts 1, 2).
        let mut counts = [0u8; 16];
        counts[..2].copy_from_slice(&[1, 2]);
        let table = Huffman::new(&counts, b"abc").unwrap();
        // 0xFF 0x00 is one byte 0xFF: bits 11 11 11 11 | 10 0 then five padding 1s.
        let data = [0xFF, 0x00, 0b1001_1111];
        let mut r = BitReader::new(&data);
        let got: Vec<u8> = (0..6).map(|_| table.decode(&mut r).unwrap()).collect();
        assert_eq!(got, b"ccccba");
        assert!(r.at_end());
        // One byte: 'b', six 'a's, then nothing.
        let mut r = BitReader::new(&[0b1000_0000]);
        let got: Vec<u8> = (0..7).map(|_| table.decode(&mut r).unwrap()).collect();
        assert_eq!(got, b"baaaaaa");
        assert_eq!(table.decode(&mut r), Err(BitError::Short));
        assert_eq!(BitReader::new(&[0x80]).bits(9), Err(BitError::Short));
        assert_eq!(BitReader::new(&[0xA5]).bits(4), Ok(0xA));
    }

    #[test]
    fn overfull_counts_are_refused() {
        let mut counts = [0u8; 16];
        counts[0] = 3; // three 1-bit codes
        assert!(Huffman::new(&counts, b"abc").is_err());
        assert!(Huffman::new(&counts, b"ab").is_err());
    }
}
