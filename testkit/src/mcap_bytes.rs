//! Byte-level surgery on MCAP files for the readers' robustness tests: the record layout
//! (`opcode u8, length u64 LE, body`) walked without a reader, so a test can cut a file at a
//! record boundary or plant a bogus length where a reader must not trust it.

use std::io::{Read, Write};

const MAGIC_LEN: usize = 8;
const CHUNK: u8 = 0x06;

/// `(opcode, start, end)` of every top-level record after the start magic, up to the first
/// record whose length runs past the end of `b`.
pub fn records(b: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut out = Vec::new();
    let mut pos = MAGIC_LEN;
    while pos + 9 <= b.len() {
        let op = b[pos];
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap());
        let Some(end) = (pos as u64 + 9).checked_add(len) else {
            break;
        };
        if end > b.len() as u64 {
            break;
        }
        out.push((op, pos, end as usize));
        pos = end as usize;
    }
    out
}

/// `b` with the length field of the first record inside its first lz4 chunk set to `len`
/// (the chunk recompressed, its sizes updated and its CRC cleared).
pub fn with_bogus_inner_length(b: &[u8], len: u64) -> Vec<u8> {
    let (_, start, end) = *records(b)
        .iter()
        .find(|r| r.0 == CHUNK)
        .expect("a chunked log");
    let body = &b[start + 9..end];
    let (st, en) = (&body[0..8], &body[8..16]);
    let cl = u32::from_le_bytes(body[28..32].try_into().unwrap()) as usize;
    let comp = &body[32..32 + cl];
    assert_eq!(comp, b"lz4", "an lz4 chunk");
    let rl = u64::from_le_bytes(body[32 + cl..40 + cl].try_into().unwrap()) as usize;
    let mut raw = Vec::new();
    lz4::Decoder::new(&body[40 + cl..40 + cl + rl])
        .unwrap()
        .read_to_end(&mut raw)
        .unwrap();
    raw[1..9].copy_from_slice(&len.to_le_bytes());
    let mut enc = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
    enc.write_all(&raw).unwrap();
    let (packed, r) = enc.finish();
    r.unwrap();
    let mut nb = Vec::new();
    nb.extend_from_slice(st);
    nb.extend_from_slice(en);
    nb.extend_from_slice(&(raw.len() as u64).to_le_bytes());
    nb.extend_from_slice(&0u32.to_le_bytes());
    nb.extend_from_slice(&(cl as u32).to_le_bytes());
    nb.extend_from_slice(comp);
    nb.extend_from_slice(&(packed.len() as u64).to_le_bytes());
    nb.extend_from_slice(&packed);
    let mut out = b[..start].to_vec();
    out.push(CHUNK);
    out.extend_from_slice(&(nb.len() as u64).to_le_bytes());
    out.extend_from_slice(&nb);
    out.extend_from_slice(&b[end..]);
    out
}
