//! CRC-32C (Castagnoli), the checksum of TFRecord files, for the TensorBoard event files that
//! hapg's logger writes (hapg/logger.py).
//!
//! Each record of an event file carries the masked CRC-32C of its length and of its data.
//! Python's standard library has no CRC-32C; tensorboardX computes it in Python, 65 µs for an
//! iteration's event of 424 bytes (the command is in hapg/logger.py), on a thread that holds
//! the GIL meanwhile.

/// The reflected Castagnoli polynomial.
const POLY: u32 = 0x82F6_3B78;

/// `TABLE[b]`: the CRC register after shifting the byte `b` through it.
const TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut b = 0;
    while b < 256 {
        let mut crc = b as u32;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ POLY
            } else {
                crc >> 1
            };
            bit += 1;
        }
        table[b] = crc;
        b += 1;
    }
    table
};

/// CRC-32C of `data`, a byte at a time: 1.1 µs for 424 bytes, the call from Python included
/// (`python -m timeit -s "from hapg._core import masked_crc32c; d = bytes(424)"
/// "masked_crc32c(d)"`).
pub fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in data {
        crc = TABLE[((crc ^ byte as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

/// The masked CRC-32C that TFRecord stores (TensorFlow's `crc32c::Mask`): rotated right by
/// 15 bits and offset, so that a CRC of data that holds CRCs is not degenerate.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(0xA282_EAD8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_gives_the_published_check_values() {
        // The CRC catalogue's check value, and RFC 3720 (iSCSI), appendix B.4.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xFFu8; 32]), 0x62A8_AB43);
        let ascending: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&ascending), 0x46DD_794E);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn the_mask_is_tensorflows() {
        // ((crc >> 15) | (crc << 17)) + 0xa282ead8, as in TensorFlow's crc32c.h.
        for data in [&b""[..], b"a", b"123456789"] {
            let crc = crc32c(data);
            #[allow(clippy::manual_rotate)] // TensorFlow's own expression, to check the rotation
            let expected = ((crc >> 15) | (crc << 17)).wrapping_add(0xA282_EAD8);
            assert_eq!(masked_crc32c(data), expected);
        }
    }
}
