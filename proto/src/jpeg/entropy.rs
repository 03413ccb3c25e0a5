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
    /// Progressive AC refinement of the band `start..=end`: a correction bit for every coefficient
    /// already non-zero, so it needs the non-zero map of the scans before it.
    AcRefine {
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
///
/// `nonzero` is, for a progressive AC scan (one component, one block per MCU), a bit per coefficient
/// of each of the component's blocks saying it is non-zero after the scans so far; AC scans update
/// it and AC refinement needs it. Without it an AC refinement scan cannot be walked.
pub(super) fn walk_interval(
    data: &[u8],
    kind: ScanKind,
    components: &[ScanComponent<'_>],
    first_mcu: u64,
    mcus: u64,
    mut nonzero: Option<&mut [u64]>,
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
                        let mut scratch = 0;
                        let block = block_of(&mut nonzero, mcu, &mut scratch)
                            .ok_or(WalkError::BadCode { mcu })?;
                        if eob_run > 0 {
                            eob_run -= 1;
                        } else {
                            eob_run =
                                ac_first_band(&mut bits, comp.ac, start, end, block).map_err(at)?;
                        }
                    }
                    ScanKind::AcRefine { start, end } => {
                        let Some(map) = nonzero.as_deref_mut() else {
                            return Err(WalkError::BadCode { mcu });
                        };
                        let block = usize::try_from(mcu)
                            .ok()
                            .and_then(|i| map.get_mut(i))
                            .ok_or(WalkError::BadCode { mcu })?;
                        ac_refine_band(&mut bits, comp.ac, start, end, block, &mut eob_run)
                            .map_err(at)?;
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

/// The non-zero map of block `mcu`, or `scratch` when no map is kept.
fn block_of<'m>(
    nonzero: &'m mut Option<&mut [u64]>,
    mcu: u64,
    scratch: &'m mut u64,
) -> Option<&'m mut u64> {
    match nonzero {
        Some(map) => usize::try_from(mcu).ok().and_then(|i| map.get_mut(i)),
        None => Some(scratch),
    }
}

fn table(t: Option<&Huffman>) -> Result<&Huffman, BitError> {
    t.ok_or(BitError::BadCode)
}

/// One DC difference: a category, then that many bits.
fn dc_difference(bits: &mut BitReader<'_>, dc: Option<&Huffman>) -> Result<(), BitError> {
    let category = table(dc)?.decode_skip(bits, |c| u32::from(c.min(MAX_DC_CATEGORY + 1)))?;
    if category > MAX_DC_CATEGORY {
        return Err(BitError::BadCode);
    }
    Ok(())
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
        // The magnitude bits are skipped with the code (a size over 10 is refused below, after
        // skipping at most 15 bits).
        let symbol = ac.decode_skip(bits, |s| u32::from(s & 0x0F))?;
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
            k += 1;
        }
    }
    if k == end + 1 {
        Ok(())
    } else {
        Err(BitError::BadCode) // a zero run past the band
    }
}

/// The band of a first progressive AC scan in one block, marking its non-zero coefficients in
/// `block`; returns how many further blocks an end-of-band run covers.
fn ac_first_band(
    bits: &mut BitReader<'_>,
    ac: Option<&Huffman>,
    start: u32,
    end: u32,
    block: &mut u64,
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
            *block |= 1 << k;
            k += 1;
        }
    }
    if k == end + 1 {
        Ok(0)
    } else {
        Err(BitError::BadCode)
    }
}

/// The band of a progressive AC refinement scan in one block (T.81 G.1.2.3, as libjpeg's
/// `decode_mcu_AC_refine`): new coefficients of magnitude 1 among the zero ones, a correction bit
/// for each one already non-zero; `eob_run` carries an end-of-band run over blocks.
fn ac_refine_band(
    bits: &mut BitReader<'_>,
    ac: Option<&Huffman>,
    start: u32,
    end: u32,
    block: &mut u64,
    eob_run: &mut u32,
) -> Result<(), BitError> {
    let ac = table(ac)?;
    let mut k = start;
    if *eob_run == 0 {
        while k <= end {
            let symbol = ac.decode(bits)?;
            let (mut zeros, size) = (u32::from(symbol >> 4), symbol & 0x0F);
            let new_coefficient = match size {
                0 if zeros < 15 => {
                    // EOBn: this block's rest and 2^n + extra - 1 more blocks are refinement only.
                    *eob_run = (1u32 << zeros) + bits.bits(zeros)?;
                    break;
                }
                0 => false, // ZRL: skip 16 zero coefficients
                1 => {
                    bits.skip(1)?; // the sign
                    true
                }
                _ => return Err(BitError::BadCode),
            };
            // Past the non-zero coefficients (a correction bit each) and `zeros` zero ones.
            loop {
                if k > end {
                    if new_coefficient {
                        return Err(BitError::BadCode);
                    }
                    break;
                }
                if *block & (1 << k) != 0 {
                    bits.skip(1)?;
                } else if zeros == 0 {
                    if new_coefficient {
                        *block |= 1 << k;
                    }
                    break;
                } else {
                    zeros -= 1;
                }
                k += 1;
            }
            k += 1;
        }
    }
    if *eob_run > 0 {
        for j in k..=end {
            if *block & (1 << j) != 0 {
                bits.skip(1)?;
            }
        }
        *eob_run -= 1;
    }
    Ok(())
}
