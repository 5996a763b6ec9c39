//! Elementwise passes over long vectors, in parallel chunks: each entry is computed by the same
//! expression whatever the chunking, so the result is bitwise that of the serial loop.

use rayon::prelude::*;

/// Vectors at least this long are cut into chunks of [`CHUNK`] entries run in parallel.
const PAR_MIN: usize = 1 << 14;
const CHUNK: usize = 4096;

/// `f(l, &mut out[l])` for every index l.
#[inline]
pub fn for_each_indexed(out: &mut [f64], f: impl Fn(usize, &mut f64) + Sync) {
    let body = |(c, o): (usize, &mut [f64])| {
        let off = c * CHUNK;
        for (t, v) in o.iter_mut().enumerate() {
            f(off + t, v);
        }
    };
    if out.len() >= PAR_MIN {
        out.par_chunks_mut(CHUNK).enumerate().for_each(body);
    } else {
        out.chunks_mut(CHUNK).enumerate().for_each(body);
    }
}
