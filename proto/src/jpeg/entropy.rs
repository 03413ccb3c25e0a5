//! Walks one scan's entropy-coded data MCU by MCU without reconstructing pixels: every Huffman code
//! and every extra bit must be there, each restart interval must end with its last MCU (only the last
//! byte's padding may follow), and the scan must hold exactly as many MCUs as the frame needs.

use super::huffman::{BitError, BitReader, Huffman};

/// Largest magnitude category of an 8-bit DC difference.
const MAX_DC_CATEGORY: u8 = 11;
/// Largest magnitude category of an 8-bit AC coefficient.
const MAX_AC_CATEGORY: u8 = 10;
/// Run/size symbol of sixteen zeros (ZRL).
const ZRL: u8 = 0xF0;
/// Index of the last coefficient of a block (zig-zag order).
const LAST_COEFFICIENT: u32 = 63;

/// What one component contributes to each MCU of a scan.
#[derive(Debug, Clone, Copy)]
pub(super) struct ScanComponent<'t> {
    /// Blocks of this component in one MCU (H x V in an interleaved scan, 1 otherwise).
    pub(super) blocks: u32,
    /// DC table, when the scan codes DC coefficients.
    pub(super) dc: Option<&'t Huffman>,
    /// AC table, when the scan codes AC coefficients.
    pub(super) ac: Option<&'t Huffman>,
}

/// What kind of coefficients a scan carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum ScanKind {
    /// Sequential (baseline or extended): every coefficient of every block.
    Sequential,
    /// Progressive, first DC scan: DC differences.
    DcFirst,
    /// Progressive DC refinement: one bit per block.
    DcRefine,
    /// Progressive, first AC scan of the band `start..=end`.
    AcFirst {
        /// First coefficient of the band.
        start: u32,
        /// Last coefficient of the band.
        end: u32,
    },
}

/// Where a walk stopped short.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum WalkError {
    /// The data of the interval ended inside this MCU (counted from the scan's start).
    Short {
        /// Index of the MCU that is incomplete.
        mcu: u64,
    },
    /// A code that no table has, or a value out of range, in this MCU.
    BadCode {
        /// Index of the MCU.
        mcu: u64,
    },
    /// The interval's data goes on past its last MCU.
    Long {
        /// Index of the first MCU after the interval.
        mcu: u64,
    },
}

/// Decodes the `mcus` MCUs of one restart interval, numbered from `first_mcu` within the scan, from
/// `data` (the interval's bytes, without the closing marker).
pub(super) fn walk_interval(
    data: &[u8],
    kind: ScanKind,
    components: &[ScanComponent<'_>],
    first_mcu: u64,
    mcus: u64,
) -> Result<(), WalkError> {
    let mut bits = BitReader::new(data);
    // An end-of-band run of a progressive AC scan, in blocks; it ends with the interval.
    let mut eob_run: u32 = 0;
    for mcu in first_mcu..first_mcu + mcus {
        let at = |e: BitError| match e {
            BitError::Short => WalkError::Short { mcu },
            BitError::BadCode => WalkError::BadCode { mcu },
        };
        for comp in components {
            for _ in 0..comp.blocks {
                match kind {
                    ScanKind::Sequential => {
                        dc_difference(&mut bits, comp.dc).map_err(at)?;
                        ac_band(&mut bits, comp.ac, 1, LAST_COEFFICIENT).map_err(at)?;
                    }
                    ScanKind::DcFirst => dc_difference(&mut bits, comp.dc).map_err(at)?,
                    ScanKind::DcRefine => bits.skip(1).map_err(at)?,
                    ScanKind::AcFirst { start, end } => {
                        if eob_run > 0 {
                            eob_run -= 1;
                        } else {
                            eob_run = ac_first_band(&mut bits, comp.ac, start, end).map_err(at)?;
                        }
                    }
                }
            }
        }
    }
    if bits.at_end() {
        Ok(())
    } else {
        Err(WalkError::Long {
            mcu: first_mcu + mcus,
        })
    }
}

fn table(t: Option<&Huffman>) -> Result<&Huffman, BitError> {
    t.ok_or(BitError::BadCode)
}

/// One DC difference: a category, then that many bits.
fn dc_difference(bits: &mut BitReader<'_>, dc: Option<&Huffman>) -> Result<(), BitError> {
    let category = table(dc)?.decode(bits)?;
    if category > MAX_DC_CATEGORY {
        return Err(BitError::BadCode);
    }
    bits.skip(u32::from(category))
}

/// The AC coefficients `start..=end` of a sequential block: run/size symbols up to an end of block.
fn ac_band(
    bits: &mut BitReader<'_>,
    ac: Option<&Huffman>,
    start: u32,
    end: u32,
) -> Result<(), BitError> {
    let ac = table(ac)?;
    let mut k = start;
    while k <= end {
        let symbol = ac.decode(bits)?;
        let (run, size) = (u32::from(symbol >> 4), symbol & 0x0F);
        if size == 0 {
            if symbol != ZRL {
                return Ok(()); // end of block
            }
            k += 16;
        } else {
            if size > MAX_AC_CATEGORY {
                return Err(BitError::BadCode);
            }
            k += run;
            if k > end {
                return Err(BitError::BadCode);
            }
            bits.skip(u32::from(size))?;
            k += 1;
        }
    }
    if k == end + 1 {
        Ok(())
    } else {
        Err(BitError::BadCode) // a zero run past the band
    }
}

/// The band of a first progressive AC scan in one block; returns how many further blocks an
/// end-of-band run covers.
fn ac_first_band(
    bits: &mut BitReader<'_>,
    ac: Option<&Huffman>,
    start: u32,
    end: u32,
) -> Result<u32, BitError> {
    let ac = table(ac)?;
    let mut k = start;
    while k <= end {
        let symbol = ac.decode(bits)?;
        let (run, size) = (u32::from(symbol >> 4), symbol & 0x0F);
        if size == 0 {
            if run < 15 {
                // EOBn: a run of 2^n + extra bits blocks, this one included.
                let extra = bits.bits(run)?;
                return Ok((1u32 << run) + extra - 1);
            }
            k += 16;
        } else {
            if size > MAX_AC_CATEGORY {
                return Err(BitError::BadCode);
            }
            k += run;
            if k > end {
                return Err(BitError::BadCode);
            }
            bits.skip(u32::from(size))?;
            k += 1;
        }
    }
    if k == end + 1 {
        Ok(0)
    } else {
        Err(BitError::BadCode)
    }
}
